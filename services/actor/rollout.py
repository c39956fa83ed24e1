"""The one act / step / episode loop, shared by the actor service, the local trainer and the
evaluator: they differ only in the sinks that take its records (the policy that acts:
:mod:`services.actor.policy`).

- :class:`Rollout`: steps the env with a policy, keeps the frame stacks, compresses each frame
  once (when a codec is given) and hands every :class:`Sink` the episode's start, each step (one
  :class:`~common.transition.RobotStep` per robot) and the episode's summary, the
  :class:`~common.wire.EpisodeEnd` message the actor publishes.

Example::

    rollout = Rollout(env, Policy(net, rng), [sink], codec="zstd", seed_of=lambda k: 100 + k)
    while ...:
        episode = rollout.step(eps)   # an EpisodeEnd when this step ended one, else None

An episode begins at the first :meth:`Rollout.step` after the previous one ended (or at
:meth:`Rollout.begin`), so nothing is reset after the last episode a caller wants.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from common.codec import Codec, compress
from common.framestack import RobotStacks
from common.transition import RobotStep
from common.wire import EpisodeEnd
from services.actor.env import Infos, Obs, Observations, Outcome, Simulator
from services.actor.policy import Policy

log = logging.getLogger("tfd.actor")


@dataclass(frozen=True)
class Start:
    """An episode's first observation; ``frames`` are its compressed (top, fpv) per robot."""

    episode: int
    env_steps: int  # env steps of this rollout before this episode
    obs: Observations
    frames: list[tuple[bytes, bytes]]


@dataclass(frozen=True)
class Step:
    """One env step of every robot: the new observation, the robots' records (frames
    compressed; empty without a codec) and the env's infos."""

    episode: int
    env_steps: int  # env steps of this rollout, this one included
    obs: Observations
    robots: list[RobotStep]
    infos: Infos


class Sink(Protocol):
    """What takes a rollout's records: the actor's chunker, the local store, a recorder."""

    def begin(self, start: Start) -> None: ...
    def step(self, step: Step) -> None: ...
    def end(self, episode: EpisodeEnd) -> None: ...


@dataclass
class RolloutCounters:
    env_steps: int = 0
    episodes: int = 0  # finished ones (from ``first_episode``)
    policy_s: float = 0.0  # in the network's forward pass
    env_s: float = 0.0  # in the simulator: steps and resets (physics and rendering)


@dataclass
class _Tally:
    score: float = 0.0
    steps: int = 0
    infos: Infos = field(default_factory=dict)


class Rollout:
    """One env, one policy, any number of sinks.

    ``seed_of(k)`` gives the reset seed of episode ``k`` (``None``, or no ``seed_of``: the
    env's own stream); episodes are numbered from ``first_episode`` (or each by ``numbers()``,
    when several rollouts of one actor share a numbering) and env steps counted from
    ``first_env_step`` (a resumed run). Each finished episode is an
    :class:`~common.wire.EpisodeEnd` of ``actor`` whose ``global_step`` is ``global_step()``
    (default: this rollout's env steps).
    """

    def __init__(
        self,
        env: Simulator,
        policy: Policy,
        sinks: Sequence[Sink] = (),
        codec: Codec | None = None,
        seed_of: Callable[[int], int | None] | None = None,
        first_episode: int = 0,
        first_env_step: int = 0,
        actor: int = 0,
        global_step: Callable[[], int] | None = None,
        numbers: Callable[[], int] | None = None,
        sim: int = 0,
    ) -> None:
        self.env = env
        self.policy = policy
        self.sinks = list(sinks)
        self.codec = codec
        self.seed_of = seed_of
        self.agents = env.possible_agents
        self.stacks = RobotStacks(self.agents, env.cfg.frame_stack)
        self.actor = actor
        self.sim = sim  # which of the actor's simulators this is (its episodes say so)
        self.global_step = global_step
        self.counters = RolloutCounters(env_steps=first_env_step, episodes=first_episode)
        self.numbers = numbers
        self._number = first_episode
        self._tally: _Tally | None = None

    @property
    def episode(self) -> int:
        """The number of the episode running (or the last one)."""
        return self._number

    def begin(self) -> Observations:
        """Reset the env for a new episode (a running one is abandoned) and tell the sinks."""
        self._number = self.numbers() if self.numbers is not None else self.counters.episodes
        start = time.perf_counter()
        seed = self.seed_of(self.episode) if self.seed_of is not None else None
        obs, _ = self.env.reset(seed=seed)
        self.counters.env_s += time.perf_counter() - start
        self.stacks.reset(obs)
        frames = [self._compress(obs[a]) for a in self.agents] if self.codec else []
        for sink in self.sinks:
            sink.begin(Start(self.episode, self.counters.env_steps, obs, frames))
        self._tally = _Tally()
        return obs

    def step(self, eps: float) -> EpisodeEnd | None:
        """One epsilon-greedy step of every robot; the episode's summary when it ended."""
        self.ready()
        start = time.perf_counter()
        actions = self.policy.act(self.stacks, eps)
        self.counters.policy_s += time.perf_counter() - start
        return self.record(actions, self.advance(actions))

    def ready(self) -> None:
        """Begin an episode unless one is running (the first step after one ended)."""
        if self._tally is None:
            self.begin()

    def advance(self, actions: npt.NDArray[np.int64]) -> Outcome:
        """The simulator's step alone (safe on another thread: it touches nothing else)."""
        start = time.perf_counter()
        result = self.env.step({a: int(actions[i]) for i, a in enumerate(self.agents)})
        return Outcome(*result, seconds=time.perf_counter() - start)

    def record(self, actions: npt.NDArray[np.int64], out: Outcome) -> EpisodeEnd | None:
        """Count the step, push the frames, compress and hand every sink its records; the
        episode's summary when it ended."""
        tally, c = self._tally, self.counters
        assert tally is not None, "record() of an episode that never began"
        c.env_s += out.seconds
        c.env_steps += 1
        obs, rewards = out.obs, out.rewards
        self.stacks.push(obs)
        robots = []
        if self.codec:
            for i, a in enumerate(self.agents):
                top, fpv = self._compress(obs[a])
                robots.append(RobotStep(
                    i, top, fpv, int(actions[i]), rewards[a], out.terms[a], out.truncs[a]
                ))  # fmt: skip
        step = Step(self.episode, c.env_steps, obs, robots, out.infos)
        for sink in self.sinks:
            sink.step(step)
        tally.score += sum(rewards.values())
        tally.steps += 1
        tally.infos = out.infos
        return self._end() if not self.env.agents else None

    def _end(self) -> EpisodeEnd:
        tally = self._tally
        assert tally is not None
        first = tally.infos[self.agents[0]]
        global_step = self.counters.env_steps if self.global_step is None else self.global_step()
        episode = EpisodeEnd(
            self.actor, self.episode, len(self.agents), tally.score, bool(first["success"]),
            int(first["collisions"]), tally.steps, global_step, self.sim,
        )  # fmt: skip
        for sink in self.sinks:
            sink.end(episode)
        self.counters.episodes += 1
        self._tally = None
        return episode

    def _compress(self, obs: Obs) -> tuple[bytes, bytes]:
        assert self.codec is not None
        return compress(obs["top"], self.codec), compress(obs["fpv"], self.codec)
