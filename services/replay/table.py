"""What the replay's workers share, under one lock: the store, its sampler and the rules of flow.

As in Reverb's ``Table``: the items (:class:`~services.replay.storage.FrameStore`), the sampler
and the rate limiter live together behind one condition variable, :attr:`ReplayTable.lock`.
Every worker (inserts, samples, priority updates, status, snapshots, the idle-stream check)
reads and writes them only while holding it, and an insert or a sample that changes what the
other side may do wakes the waiters (``lock.notify_all()``). A wait ends at :attr:`stop` too, so
the node's stop never hangs on a held-back request.

The rate limiter's ratio is ``replay.samples_per_insert``, by default the local trainer's
(Algorithm 1's): ``batch_size * updates_per_env_step / num_robots`` samples per inserted
transition.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Hashable
from pathlib import Path

from common.config import Config
from common.diskspace import DiskState, free_bytes
from common.wire import ReplayStatus
from services.replay.durability import Restored
from services.replay.flow import Freshness, Rate, RateLimiter, ReplayCounters
from services.replay.streams import IdleStreams

log = logging.getLogger("tfd.replay")
POLL_S = 0.1  # a wait looks at stop at least this often


class ReplayTable:
    """The store, sampler, limiter and counters of one replay, and the lock that guards them."""

    def __init__(
        self, config: Config, restored: Restored, stop: threading.Event, run_dir: Path
    ) -> None:
        cfg, lc = config.replay, config.learner
        spi = cfg.samples_per_insert or (
            lc.batch_size * lc.updates_per_env_step / config.world.num_robots
        )
        self.limiter = RateLimiter(spi, cfg.min_size_transitions, cfg.rate_error_buffer)
        self.lock = threading.Condition()
        self.stop = stop
        self.store, self.sampler = restored.store, restored.sampler
        self.counters = ReplayCounters(sampled=restored.sampled)
        self.sample_rate = Rate()
        self.freshness = Freshness()
        self.disk = DiskState()  # what a full disk keeps from being written (diskspace)
        self.run_dir = run_dir  # the run folder, whose disk the disk state and free_bytes are of
        self.streams = IdleStreams(cfg.stream_idle_s, self.store.open_streams, time.monotonic())
        self._rates = (time.monotonic(), self.store.inserted, 0)

    def wait(self, ready: Callable[[], bool]) -> float:
        """Under the lock: wait on it until ``ready()`` or :attr:`stop`; the seconds waited."""
        start = time.monotonic()
        while not ready() and not self.stop.is_set():
            self.lock.wait(POLL_S)
        return time.monotonic() - start

    def count_refused(self, reason: str) -> None:
        """Count a refused message by its reason (``refused_by_reason``); takes the lock."""
        with self.lock:
            self.counters.refused_by_reason[reason] += 1

    def close_idle_streams(self, now: float) -> list[Hashable]:
        """Close the streams :class:`IdleStreams` finds idle (their frames freed); at most once
        per its check interval, as it walks every stream under the lock. The keys closed."""
        if not self.streams.due(now):
            return []
        with self.lock:
            idle = self.streams.idle(now)
            for key in idle:
                self.store.close_stream(key)
        if idle:
            log.info("closed %d streams idle for over %g s", len(idle), self.streams.idle_s)
        return idle

    def next_window(self) -> None:
        """A stats window ends: the freshness figures are those of the window just ended."""
        with self.lock:
            self.freshness.window()

    def status(self, rejected: dict[str, int]) -> ReplayStatus:
        """The replay's figures, with the node's ``rejected`` counts; the rates are since the
        previous call."""
        with self.lock:
            now = time.monotonic()
            then, inserted, sampled = self._rates
            dt = max(now - then, 1e-9)
            store, c, lag = self.store, self.counters, self.freshness.figures
            self._rates = (now, store.inserted, c.sampled)
            return ReplayStatus(
                size=int(store.size), inserted=int(store.inserted), sampled=c.sampled,
                insert_per_s=(store.inserted - inserted) / dt,
                sample_per_s=(c.sampled - sampled) / dt,
                frame_bytes=int(store.frame_bytes), frames_held=int(store.frames_held),
                duplicates=c.duplicates, insert_blocked_s=c.insert_blocked_s,
                sample_blocked_s=c.sample_blocked_s, capacity=int(store.capacity),
                refused_by_reason=dict(c.refused_by_reason), rejected=rejected,
                insert_lag_versions_mean=lag.lag_versions_mean,
                insert_lag_versions_p95=lag.lag_versions_p95,
                insert_lag_s_mean=lag.lag_s_mean, insert_lag_s_p95=lag.lag_s_p95,
                disk_full=self.disk.full, free_bytes=free_bytes(self.run_dir),
            )  # fmt: skip
