"""Several simulators per actor (``actor.envs``): one batched forward for all their robots.

:class:`Rollouts` steps K :class:`~services.actor.rollout.Rollout` s together. Each keeps its own
PyBullet client, episode stream and sinks, so its robots' streams (chunks, n-step links,
episodes) are exactly those of an actor with one simulator; the actor numbers its robots
``k * N + r`` (simulator ``k``, robot ``r``) and its episodes with one counter across the K.
The policy acts for all K x N robots in one forward: a batch of 8 costs half as much per robot
as a batch of 1-2 on a CPU.

With overlap (``actor.overlap``), the K simulators are split into two groups and a second
thread steps one group's simulators while the main thread runs the other group's forward, as
Sample Factory's double-buffered sampling and EnvPool's async mode do: torch releases the GIL
in its kernels, so on two cores a step costs about max(simulator, forward) instead of their
sum. Only the simulators' ``step`` runs on that thread; the records, the sinks (chunks, the
outbox, telemetry) and the weights stay on the main thread. The actions of a group are chosen
from its newest observation, as without overlap; they may come from weights one publication
older, as with any actor.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import numpy.typing as npt

from common.wire import EpisodeEnd
from services.actor.rollout import Outcome, Policy, Rollout, RolloutCounters

Actions = list[npt.NDArray[np.int64]]


def overlap_on(setting: str, envs: int) -> bool:
    """``actor.overlap``: "on", "off", or "auto" (on where there are two simulators or more
    and this process may run on two cores or more)."""
    if setting != "auto":
        return setting == "on"
    return envs >= 2 and len(os.sched_getaffinity(0)) >= 2


class Rollouts:
    """K rollouts stepped together by one policy; ``overlap`` as the module says (needs K >= 2;
    with K = 1 it is ignored)."""

    def __init__(self, rollouts: Sequence[Rollout], policy: Policy, overlap: bool) -> None:
        if not rollouts:
            raise ValueError("Rollouts needs at least one rollout")
        self.rollouts = list(rollouts)
        self.policy = policy
        self.overlap = overlap and len(self.rollouts) >= 2
        half = (len(self.rollouts) + 1) // 2
        self.groups = (self.rollouts[:half], self.rollouts[half:])
        self._pool = ThreadPoolExecutor(1, "sim-step") if self.overlap else None
        self._pending: Actions | None = None  # group 0's next actions (overlap)
        self.policy_s = 0.0

    @property
    def first(self) -> Rollout:
        return self.rollouts[0]

    @property
    def counters(self) -> RolloutCounters:
        """The K rollouts' counters summed; ``policy_s`` is that of the shared forward."""
        total = RolloutCounters(policy_s=self.policy_s)
        for r in self.rollouts:
            total.env_steps += r.counters.env_steps
            total.episodes += r.counters.episodes
            total.env_s += r.counters.env_s
        return total

    def begin(self) -> None:
        for r in self.rollouts:
            r.begin()
        self._pending = None

    def step(self, eps: float) -> list[EpisodeEnd]:
        """One step of every simulator; the episodes that ended."""
        if not self.overlap:
            actions = self._act(self.rollouts, eps)
            return self._record(self.rollouts, actions, _advance(self.rollouts, actions))
        assert self._pool is not None
        g0, g1 = self.groups
        a0 = self._pending if self._pending is not None else self._act(g0, eps)
        stepping = self._pool.submit(_advance, g0, a0)
        a1 = self._act(g1, eps)  # while group 0's simulators step
        out0 = stepping.result()
        stepping = self._pool.submit(_advance, g1, a1)
        ended = self._record(g0, a0, out0)
        self._pending = self._act(g0, eps)  # while group 1's simulators step
        ended += self._record(g1, a1, stepping.result())
        return ended

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def _act(self, group: Sequence[Rollout], eps: float) -> Actions:
        """One forward for every robot of ``group`` (each begins an episode if it must)."""
        for r in group:
            r.ready()
        batches = [r.stacks.batch() for r in group]
        top = np.concatenate([t for t, _ in batches]) if len(batches) > 1 else batches[0][0]
        fpv = np.concatenate([f for _, f in batches]) if len(batches) > 1 else batches[0][1]
        start = time.perf_counter()
        actions = self.policy.act_on(top, fpv, eps)
        self.policy_s += time.perf_counter() - start
        cuts = np.cumsum([len(t) for t, _ in batches])[:-1]
        return list(np.split(actions, cuts))

    @staticmethod
    def _record(
        group: Sequence[Rollout], actions: Actions, outs: list[Outcome]
    ) -> list[EpisodeEnd]:
        ended = []
        for r, a, out in zip(group, actions, outs, strict=True):
            episode = r.record(a, out)
            if episode is not None:
                ended.append(episode)
        return ended


def _advance(group: Sequence[Rollout], actions: Actions) -> list[Outcome]:
    return [r.advance(a) for r, a in zip(group, actions, strict=True)]
