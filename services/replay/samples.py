"""The sample path: what the replay answers a learner's sample request, and its priority updates.

A request is answered with a mini-batch (:func:`~services.replay.sampler.draw`) once
``replay.min_size_transitions`` are stored and while the learner is not ahead of the rate
limiter's ratio; the time it waits is counted (``sample_blocked_s``) and each answer moves the
limiter on and wakes held-back inserts. A request still held back after
:data:`SAMPLE_HOLD_FRACTION` of its own timeout (counted from its arrival) is answered
``"timeout"`` (held back: ask again), so the asker hears the replay before it gives up on it: a
learner that hears nothing for its whole timeout, as in the warm-up to the minimum size (minutes
with a few actors), takes the replay for unreachable and reopens its session. Each request's
``weights_version`` is the learner's version for the freshness figures.

Priority updates name transition ids; an id whose ring position has since been overwritten is
ignored.
"""

from __future__ import annotations

import time

import numpy as np

from common.config import Config
from common.wire import ErrorReply, Priorities, Sample, SampleRequest
from services.replay.sampler import draw
from services.replay.table import ReplayTable

SAMPLE_HOLD_FRACTION = 0.5


class SamplePath:
    """The sample worker's and the priority worker's rules, over the replay's shared table."""

    def __init__(self, config: Config, table: ReplayTable, rng: np.random.Generator) -> None:
        self.config = config
        self.table = table
        self.rng = rng

    def sample(self, request: SampleRequest, arrived: float) -> Sample | ErrorReply | None:
        """The answer to ``request``, which arrived at ``arrived`` (monotonic seconds): a
        mini-batch, or ``ErrorReply("timeout")`` (held back: nothing sampled); ``None`` when
        the replay is stopping (no answer)."""
        t, c = self.table, self.table.counters
        deadline = arrived + SAMPLE_HOLD_FRACTION * request.timeout_ms / 1000
        with t.lock:
            t.freshness.learner_at(request.weights_version, arrived)
            c.sample_blocked_s += t.wait(
                lambda: (
                    time.monotonic() >= deadline
                    or t.limiter.can_sample(
                        t.store.inserted, c.sampled, t.store.size, request.batch
                    )
                )
            )
            if t.stop.is_set():
                return None
            if time.monotonic() >= deadline:  # held back: "ask again", nothing sampled
                return ErrorReply("timeout", "no sample before the deadline")
            learner = self.config.learner
            sample, _ = draw(
                t.store, t.sampler, self.rng, request.batch, learner.n_step, learner.gamma
            )
            c.sampled += request.batch
            t.sample_rate.per_s(time.monotonic(), c.sampled)
            t.lock.notify_all()
        return sample

    def update_priorities(self, msg: Priorities) -> None:
        """The learner's TD errors of the ids it trained on, into the sampler."""
        t = self.table
        with t.lock:
            known = [
                (t.store.position(int(i)), td)
                for i, td in zip(msg.ids, msg.priorities, strict=True)
            ]
            kept = [(pos, td) for pos, td in known if pos is not None]  # evicted ids: ignored
            if kept:
                positions = np.array([pos for pos, _ in kept], dtype=np.int64)
                t.sampler.update(positions, np.array([td for _, td in kept], dtype=np.float32))
