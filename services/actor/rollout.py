"""The one act / step / episode loop, shared by the actor service, the local trainer and the
evaluator: they differ only in the sinks that take its records.

- :class:`Policy`: the robots' stacks -> Q values (one batched forward for all robots) ->
  epsilon-greedy actions; without a network (or at epsilon 1) uniform actions, no forward.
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

import contextlib
import copy
import functools
import logging
import threading
import time
from collections.abc import Callable, Collection, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Protocol, cast

import numpy as np
import numpy.typing as npt
import torch

from common.codec import Codec, compress
from common.config import ConfigError
from common.exploration import epsilon_greedy
from common.framestack import FRAME_STACK, RobotStacks
from common.model import NUM_ACTIONS, QNetwork, to_bf16
from common.precision import ACTOR_BF16_ALLOWANCE, Choice, candidates_on, choose, time_calls
from common.transition import RobotStep
from common.wire import EpisodeEnd
from services.actor.env import Infos, Obs, Observations, Outcome, Simulator

log = logging.getLogger("tfd.actor")


class SwappedNetwork:
    """Two copies of a policy's network, so that new weights never wait for a forward: they
    are loaded into the copy no forward is using, which then takes the other's place. An
    actor's step loop runs at a lower CPU priority than its weights thread
    (``actor.step_nice``); with one network, the load waited on a lock held by a forward the
    scheduler had paused (up to 45 ms seen at 4 actors on 2 cores).

    :meth:`forward` gives the current network, locked for the forward; :meth:`load` runs
    ``fill(spare)`` under the spare's lock and then makes it current, so a forward sees one
    publication whole, never part of one. Loads are serialised with each other."""

    def __init__(self, net: QNetwork) -> None:
        self._nets = (net, copy.deepcopy(net))
        self._locks = (threading.Lock(), threading.Lock())
        self._loading = threading.Lock()
        self._current = 0

    @property
    def current(self) -> QNetwork:
        return self._nets[self._current]

    @contextlib.contextmanager
    def forward(self) -> Iterator[QNetwork]:
        k = self._current
        with self._locks[k]:  # a load into it (a later one) finishes first, then it is whole
            yield self._nets[k]

    def load(self, fill: Callable[[QNetwork], None]) -> None:
        """``fill`` the spare copy and make it current; if ``fill`` raises, nothing changes
        (``fill`` must leave the network as it was then, as :func:`load_weights` does)."""
        with self._loading:
            spare = 1 - self._current
            with self._locks[spare]:
                fill(self._nets[spare])
            self._current = spare


Forward = Callable[[QNetwork, torch.Tensor, torch.Tensor], torch.Tensor]


def eager_forward(net: QNetwork, top: torch.Tensor, fpv: torch.Tensor) -> torch.Tensor:
    """``net(top, fpv)``: a policy's forward, as PyTorch runs it op by op."""
    q: torch.Tensor = net(top, fpv)
    return q


# graphs of eager_forward one process may compile (a batch size and precision each): past
# Dynamo's default of 8 it would run the rest eagerly, with a warning (tfd bench e2e's table
# times 5 batch sizes in 2 precisions)
RECOMPILE_LIMIT = 32


@functools.cache
def compiled_forward() -> Forward:
    """:func:`eager_forward` through ``torch.compile`` (inductor), one per process: it takes
    the network as an argument, so both copies of a :class:`SwappedNetwork` run the one
    compiled graph, and weights loaded in place are the ones it computes with (no recompile).
    Each batch size gets a graph of its own (``dynamic=False``), compiled at its first call;
    inductor compiles in this process (no pool of compile workers left behind)."""
    import torch._dynamo.config as dynamo
    import torch._inductor.config as inductor

    inductor.compile_threads = 1
    dynamo.recompile_limit = max(dynamo.recompile_limit, RECOMPILE_LIMIT)
    return cast(Forward, torch.compile(eager_forward, dynamic=False))


class Policy:
    """Epsilon-greedy on a network's Q values; ``net=None`` is the uniform-random policy.
    ``precision="bf16"`` runs the forward under bf16 autocast (as the learner trains). ``net``
    may be a :class:`SwappedNetwork` (an actor's, which loads new weights while it acts).
    ``forward`` runs the network (:func:`eager_forward`, or :func:`compiled_forward`'s)."""

    def __init__(
        self,
        net: QNetwork | SwappedNetwork | None,
        rng: np.random.Generator,
        precision: str = "fp32",
        forward: Forward = eager_forward,
    ) -> None:
        # whether there is a network (a SwappedNetwork's first copy: which one acts is _use's)
        self.net = net.current if isinstance(net, SwappedNetwork) else net
        self._use: Callable[[], AbstractContextManager[QNetwork]] = (
            net.forward if isinstance(net, SwappedNetwork) else self._the_one
        )
        self.rng = rng
        self.precision = precision
        self.forward = forward

    @contextlib.contextmanager
    def _the_one(self) -> Iterator[QNetwork]:
        assert self.net is not None
        yield self.net

    @torch.no_grad()
    def q_values(
        self, top: npt.NDArray[np.uint8], fpv: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.float32]:
        """Q ``[R, 3]`` of stacks ``[R, 4, 64, 64]``: one forward for all rows (zeros without a
        network)."""
        if self.net is None:
            return np.zeros((len(top), NUM_ACTIONS), dtype=np.float32)
        with self._use() as net:
            t = net.prepare(torch.from_numpy(np.ascontiguousarray(top)))
            f = net.prepare(torch.from_numpy(np.ascontiguousarray(fpv)))
            bf16 = self.precision == "bf16"
            with torch.autocast(t.device.type, dtype=torch.bfloat16, enabled=bf16):
                q: npt.NDArray[np.float32] = self.forward(net, t, f).float().cpu().numpy()
        return q

    def act(self, stacks: RobotStacks, eps: float) -> npt.NDArray[np.int64]:
        """One action per robot of ``stacks``: :meth:`act_on` their batch."""
        return self.act_on(*stacks.batch(), eps)

    def act_on(
        self, top: npt.NDArray[np.uint8], fpv: npt.NDArray[np.uint8], eps: float
    ) -> npt.NDArray[np.int64]:
        """One action per row; at ``eps >= 1`` the forward is skipped (it would not count),
        and without a network every action is uniform whatever ``eps`` says."""
        if self.net is None:
            eps = 1.0
        if eps >= 1.0:
            q = np.zeros((len(top), NUM_ACTIONS), dtype=np.float32)
        else:
            q = self.q_values(top, fpv)
        return epsilon_greedy(q, eps, self.rng)


TIMING_S = 0.1  # each candidate precision, each round, at start (actor.precision = "auto")


def choose_policy_precision(net: QNetwork, batch: int) -> Choice:
    """``actor.precision = "auto"``: time the forward of ``batch`` stacks (one per robot) in
    each candidate precision on the network's device and keep the faster, bf16 while within
    :data:`~common.precision.ACTOR_BF16_ALLOWANCE` of fp32 (it halves the weights an actor
    takes); bf16 is timed as an actor runs it, on a copy of the network kept in bf16
    (:func:`~common.model.to_bf16`)."""
    device = next(net.parameters()).device
    frames = np.zeros((batch, FRAME_STACK, 64, 64), dtype=np.uint8)
    rng = np.random.default_rng(0)
    nets = {"fp32": net, "bf16": to_bf16(copy.deepcopy(net))}

    def timer(precision: str) -> float:
        policy = Policy(nets[precision], rng, precision)
        return time_calls(lambda: policy.q_values(frames, frames), 3, TIMING_S, device)

    layout = str(net.input_format)
    key = ("policy", net.variant, layout, batch, str(device), torch.get_num_threads())
    return choose(key, timer, candidates_on(device), {"bf16": ACTOR_BF16_ALLOWANCE})


def choose_policy_compile(
    net: QNetwork, batches: Collection[int], precision: str, setting: str
) -> tuple[Forward, Choice]:
    """``actor.compile``: the forward a policy of ``net`` (as it will act: in bf16 where
    ``precision`` is) runs at each of ``batches``, and how it was chosen. "off": the eager
    one. "on" and "auto" compile it for each batch first (seconds each; inductor's cache
    makes later starts faster); "auto" then times both at the largest batch, in
    alternation, and keeps the faster (:func:`~common.precision.choose`). Where compiling
    fails (no C++ compiler, say), "auto" warns and keeps the eager forward, and "on" raises
    :class:`~common.config.ConfigError` saying why."""
    if setting == "off":
        return eager_forward, Choice("eager")
    device = next(net.parameters()).device
    rng = np.random.default_rng(0)
    compiled = compiled_forward()
    stacks = {b: np.zeros((b, FRAME_STACK, 64, 64), dtype=np.uint8) for b in sorted(batches)}
    start = time.perf_counter()
    try:
        for frames in stacks.values():
            Policy(net, rng, precision, compiled).q_values(frames, frames)
    except Exception as exc:  # dynamo and inductor raise errors of many types
        first = (str(exc).strip().splitlines() or [""])[0][:300]  # the rest: dynamo's advice
        why = f"torch.compile failed: {exc.__class__.__name__}: {first}"
        if setting == "on":
            raise ConfigError(
                f"actor.compile = 'on', but {why}; set actor.compile = 'auto' or 'off'",
                "actor.compile",
            ) from exc
        log.warning("actor.compile = 'auto': %s; the policy runs eagerly", why)
        return eager_forward, Choice("eager", why="auto: torch.compile failed")
    log.info("policy forward compiled for batch %s in %.1f s",
             ", ".join(map(str, stacks)), time.perf_counter() - start)  # fmt: skip
    if setting == "on":
        return compiled, Choice("compiled")
    frames = stacks[max(stacks)]
    forwards = {"eager": eager_forward, "compiled": compiled}

    def timer(kind: str) -> float:
        policy = Policy(net, rng, precision, forwards[kind])
        return time_calls(lambda: policy.q_values(frames, frames), 3, TIMING_S, device)

    key = ("compile", net.variant, precision, max(stacks), str(device), torch.get_num_threads())
    choice = choose(key, timer, tuple(forwards))
    return forwards[choice.precision], choice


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
