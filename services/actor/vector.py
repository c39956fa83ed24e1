"""Several simulators per actor (``actor.envs``): one batched forward for all their robots.

:class:`Rollouts` steps K :class:`~services.actor.rollout.Rollout` s together. Each keeps its own
PyBullet client, episode stream and sinks, so its robots' streams (chunks, n-step links,
episodes) are exactly those of an actor with one simulator; the actor numbers its robots
``k * N + r`` (simulator ``k``, robot ``r``) and its episodes with one counter across the K.
The policy acts for all K x N robots in one forward: a batch of 8 costs half as much per robot
as a batch of 1-2 on a CPU.

With overlap (``actor.overlap``), the K simulators live in a process of their own
(:class:`~services.actor.simproc.SimProcess`) and are split into two groups: the actor sends one
group's actions and runs the other group's forward while they step, as Sample Factory's
double-buffered sampling and EnvPool's async mode do, so on two cores a step costs about
max(simulator, forward) instead of their sum. A thread in the actor's own process cannot do
this: PyBullet keeps the GIL while it steps and renders (measured slower than no overlap).
Group 0's next step is asked for as soon as its actions are chosen, before group 1's results
are read, so the simulators always have a step queued; a simulator whose episode ends begins
the next at once, in that process, where its episodes are on its own stream (no ``seed_of``),
so a reset does not wait for the actor either. The actions of a group are chosen from
its newest observation, as without overlap; they may come from weights one publication older,
as with any actor. The records, the sinks (chunks, the outbox, telemetry) and the weights stay
in the actor's process.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from common.wire import EpisodeEnd
from services.actor.env import Outcome
from services.actor.policy import Policy
from services.actor.rollout import Rollout, RolloutCounters
from services.actor.simproc import SimProcess

Actions = list[npt.NDArray[np.int64]]


def overlap_on(setting: str, envs: int) -> bool:
    """``actor.overlap``: "on", "off", or "auto" (on where this process may run on two cores
    or more); never with one simulator."""
    if envs < 2:
        return False
    if setting != "auto":
        return setting == "on"
    return len(os.sched_getaffinity(0)) >= 2


class Rollouts:
    """K rollouts stepped together by one policy; with ``sims`` (the process whose simulators
    the rollouts' envs are, in order), overlapped as the module says (needs K >= 2)."""

    def __init__(
        self,
        rollouts: Sequence[Rollout],
        policy: Policy,
        sims: SimProcess | None = None,
    ) -> None:
        if not rollouts:
            raise ValueError("Rollouts needs at least one rollout")
        self.rollouts = list(rollouts)
        self.policy = policy
        if sims is not None and [r.env for r in self.rollouts] != sims.envs:
            raise ValueError("Rollouts: the rollouts' envs must be the process's, in order")
        self.sims = sims  # closed by close(), even where it cannot overlap (K = 1)
        self.overlap = sims is not None and len(self.rollouts) >= 2
        half = (len(self.rollouts) + 1) // 2
        self.groups = (self.rollouts[:half], self.rollouts[half:])
        self._ks = (list(range(half)), list(range(half, len(self.rollouts))))
        self._asked: tuple[Actions, int] | None = None  # group 0's next step: actions, ticket
        # episodes on the simulators' own streams: the process begins the next one itself
        self._resets = all(r.seed_of is None for r in self.rollouts)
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
        if self._asked is not None and self.sims is not None:
            self.sims.wait(self._asked[1])  # stepped, and abandoned with its episode
        self._asked = None
        for r in self.rollouts:
            r.begin()

    def step(self, eps: float) -> list[EpisodeEnd]:
        """One step of every simulator; the episodes that ended."""
        if self.sims is None or not self.overlap:
            actions = self._act(self.rollouts, eps)
            return self._record(self.rollouts, actions, self._advance(self.rollouts, actions))
        sims, (g0, g1), (k0, k1) = self.sims, self.groups, self._ks
        if self._asked is None:
            a0 = self._act(g0, eps)
            asked0 = sims.send_step(k0, a0, self._resets)
        else:
            a0, asked0 = self._asked
        a1 = self._act(g1, eps)  # while group 0's simulators step
        asked1 = sims.send_step(k1, a1, self._resets)
        ended = self._record(g0, a0, sims.wait(asked0))
        self._asked = None
        a0 = self._act(g0, eps)  # while group 1's simulators step
        self._asked = (a0, sims.send_step(k0, a0, self._resets))
        ended += self._record(g1, a1, sims.wait(asked1))
        return ended

    def close(self) -> None:
        """Close the simulators' process, if given one (the envs are the caller's otherwise)."""
        if self.sims is not None:
            self.sims.close()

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

    def _advance(self, group: Sequence[Rollout], actions: Actions) -> list[Outcome]:
        return [r.advance(a) for r, a in zip(group, actions, strict=True)]


def forward_batches(envs: int, robots: int, overlap: bool) -> set[int]:
    """The batch sizes of the policy's forwards over ``envs`` simulators of ``robots`` robots
    each: one per half (:attr:`Rollouts.groups`) with overlap, else one; known before the
    rollouts are built, so the forward is compiled for them first."""
    if not overlap or envs < 2:
        return {envs * robots}
    half = (envs + 1) // 2
    return {half * robots, (envs - half) * robots}
