"""The policy an actor, the local trainer and the evaluator act with, assembled in one place.

- :class:`Policy`: the robots' stacks -> Q values (one batched forward for all robots) ->
  epsilon-greedy actions; without a network (or at epsilon 1) uniform actions, no forward.
- :class:`SwappedNetwork`: an actor's two copies of the network, so new weights never wait for
  a forward.
- :func:`assemble_policy`: a network and the settings -> a ready policy: the precision chosen
  (``actor.precision``: timed at start under "auto"), a bf16 copy of the weights where it acts
  in bf16, the swapped pair, the forward compiled or not (``actor.compile``).

Example::

    ready = assemble_policy(net, rng, batches=[8], precision="auto", compile="off",
                            swapped=True)
    ready.policy.act(stacks, eps)
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import threading
import time
from collections.abc import Callable, Collection, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import cast

import numpy as np
import numpy.typing as npt
import torch

from common.config import ConfigError
from common.exploration import epsilon_greedy
from common.framestack import FRAME_STACK, RobotStacks
from common.model import NUM_ACTIONS, QNetwork, to_bf16
from common.precision import ACTOR_BF16_ALLOWANCE, Choice, candidates_on, choose, time_calls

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

    @property
    def copies(self) -> tuple[QNetwork, QNetwork]:
        """Both copies: the current one and the spare."""
        return self._nets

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
class ReadyPolicy:
    """What :func:`assemble_policy` made: the ``policy``, its pair of networks (``nets``, for
    loading weights; None where it acts on the network it was given), and how its
    ``precision`` and its forward (``compiled``) were chosen."""

    policy: Policy
    nets: SwappedNetwork | None
    precision: Choice
    compiled: Choice


def assemble_policy(
    net: QNetwork,
    rng: np.random.Generator,
    batches: Collection[int],
    precision: str = "fp32",
    compile: str = "off",
    swapped: bool = False,
) -> ReadyPolicy:
    """A ready policy on ``net`` (on its device already) for forwards of ``batches`` rows.

    ``precision`` "auto" times fp32 and bf16 (:func:`choose_policy_precision`), else it is
    taken as given. ``swapped``: act on a :class:`SwappedNetwork` of ``net`` (an actor, which
    loads publications while it acts), kept in bf16 where it acts in bf16 (a forward under
    bf16 autocast rounds each weight to bf16 anyway: the same actions, half the bytes, no
    cast per forward). Otherwise the policy acts on ``net`` itself (the local trainer acts
    with the network it trains; the evaluator with the one it loaded). ``compile``:
    :func:`choose_policy_compile`."""
    chosen = (
        choose_policy_precision(net, max(batches)) if precision == "auto" else Choice(precision)
    )
    bf16 = chosen.precision == "bf16"
    nets = SwappedNetwork(to_bf16(net) if bf16 else net) if swapped else None
    acting = nets.current if nets is not None else net
    policy = Policy(nets if nets is not None else net, rng, chosen.precision)
    policy.forward, compiled = choose_policy_compile(acting, batches, chosen.precision, compile)
    return ReadyPolicy(policy, nets, chosen, compiled)
