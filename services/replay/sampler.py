"""Samplers over the ring positions of a :class:`~services.replay.storage.FrameStore`.

- :class:`UniformSampler`: the paper's uniform mini-batches.
- :class:`PrioritizedSampler`: proportional prioritised replay (Schaul et al.): position ``i`` is
  drawn with probability ``p_i**alpha / sum_k p_k**alpha`` from a :class:`SumTree`, new
  transitions get the largest priority seen so far, and rows carry importance weights
  ``(N * P(i)) ** -beta / max``. Priorities are updated by ring position (the replay maps
  transition ids to positions and ignores an id whose position has since been overwritten).

Both follow the :class:`Sampler` protocol; :func:`make_sampler` builds the configured one and
:func:`draw` turns a sampler's draw into the mini-batch the learner trains on::

    sampler = make_sampler(config.replay)
    sampler.insert(tid % store.capacity)                  # after each store.append
    sample, positions = draw(store, sampler, rng, 32, n_step=1, gamma=0.99)
    sampler.update(positions, td_error)                   # after the update
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from common.config import ReplayConfig
from common.wire import Sample
from services.replay.storage import FrameStore

Positions = npt.NDArray[np.int64]


@dataclass(frozen=True)
class SamplerState:
    """What a sampler keeps across a restart: the sum tree of the priorities (``None`` for a
    sampler without priorities) and the largest priority seen so far."""

    tree: npt.NDArray[np.float64] | None = None  # [2 * leaves] the SumTree's array
    max_priority: float = 1.0


class Sampler(Protocol):
    """Chooses the ring positions of a mini-batch, with their importance weights."""

    def insert(self, position: int) -> None:
        """A new transition was stored at ``position``."""

    def sample(
        self, rng: np.random.Generator, batch: int, size: int
    ) -> tuple[Positions, npt.NDArray[np.float32]]:
        """``batch`` positions in ``[0, size)`` and their weights ``[batch]``."""
        ...

    def update(self, positions: Positions, td_error: npt.NDArray[np.float32]) -> None:
        """The TD errors of a trained mini-batch, by position."""

    def state(self) -> SamplerState:
        """A copy of what the sampler must keep across a restart."""
        ...

    def restore(self, state: SamplerState, size: int) -> None:
        """Continue from ``state``, over a store holding ``size`` transitions."""


def importance_weights(
    probabilities: npt.NDArray[np.float64], size: int, beta: float
) -> npt.NDArray[np.float32]:
    """Prioritised-replay weights ``(size * P(i)) ** -beta``, divided by their maximum."""
    w = np.power(size * probabilities, -beta)
    out: npt.NDArray[np.float32] = (w / w.max()).astype(np.float32)
    return out


class SumTree:
    """A binary tree of sums over ``capacity`` leaves, in one array; sampling is vectorised."""

    def __init__(self, capacity: int) -> None:
        self.leaves = 1 << max(capacity - 1, 1).bit_length()
        self.capacity = capacity
        self.tree = np.zeros(2 * self.leaves, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def get(self, positions: Positions) -> npt.NDArray[np.float64]:
        return self.tree[self.leaves + positions]

    def set(self, positions: Positions, values: npt.NDArray[np.float64]) -> None:
        """Set leaves and refresh their ancestors (duplicates: the last value wins)."""
        nodes = self.leaves + np.asarray(positions, dtype=np.int64)
        self.tree[nodes] = values
        nodes = np.unique(nodes // 2)
        while nodes[0] >= 1:
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]
            if nodes[0] == 1:
                break
            nodes = np.unique(nodes // 2)

    def find(self, mass: npt.NDArray[np.float64]) -> Positions:
        """For each value in ``[0, total)``: the leaf where the running sum passes it."""
        nodes = np.ones(len(mass), dtype=np.int64)
        mass = mass.copy()
        while nodes[0] < self.leaves:
            left = 2 * nodes
            go_right = mass >= self.tree[left]
            mass = np.where(go_right, mass - self.tree[left], mass)
            nodes = np.where(go_right, left + 1, left)
        return np.minimum(nodes - self.leaves, self.capacity - 1)


class UniformSampler:
    """Uniform over the occupied positions ``[0, size)``; nothing to save."""

    def insert(self, position: int) -> None:
        """Nothing to remember."""

    def sample(
        self, rng: np.random.Generator, batch: int, size: int
    ) -> tuple[Positions, npt.NDArray[np.float32]]:
        return rng.integers(size, size=batch), np.ones(batch, dtype=np.float32)

    def update(self, positions: Positions, td_error: npt.NDArray[np.float32]) -> None:
        """Uniform sampling ignores priorities."""

    def state(self) -> SamplerState:
        return SamplerState()

    def restore(self, state: SamplerState, size: int) -> None:
        """Priorities saved by a prioritised replay are ignored."""


class PrioritizedSampler:
    """Proportional prioritisation with a sum tree."""

    def __init__(
        self, capacity: int, alpha: float = 0.6, beta: float = 0.4, eps: float = 1e-3
    ) -> None:
        self.tree = SumTree(capacity)
        self.alpha, self.beta, self.eps = alpha, beta, eps
        self.max_priority = 1.0

    def insert(self, position: int) -> None:
        self.tree.set(np.array([position]), np.array([self.max_priority**self.alpha]))

    def sample(
        self, rng: np.random.Generator, batch: int, size: int
    ) -> tuple[Positions, npt.NDArray[np.float32]]:
        """Stratified: one draw in each of ``batch`` equal slices of the total mass."""
        total = self.tree.total
        mass = (np.arange(batch) + rng.random(batch)) * (total / batch)
        positions = self.tree.find(mass)
        probabilities = self.tree.get(positions) / total
        return positions, importance_weights(probabilities, size, self.beta)

    def update(self, positions: Positions, td_error: npt.NDArray[np.float32]) -> None:
        finite = np.nan_to_num(np.abs(td_error.astype(np.float64)), nan=0.0, posinf=0.0)
        priority = finite + self.eps
        self.max_priority = max(self.max_priority, float(priority.max()))
        self.tree.set(positions, priority**self.alpha)

    def state(self) -> SamplerState:
        return SamplerState(self.tree.tree.copy(), self.max_priority)

    def restore(self, state: SamplerState, size: int) -> None:
        """Take the saved priorities; without them (saved by a uniform replay, or by one of
        another capacity) every one of the ``size`` stored transitions gets the same priority."""
        self.tree = SumTree(self.tree.capacity)
        if state.tree is not None and len(state.tree) == len(self.tree.tree):
            self.tree.tree[:] = state.tree
            self.max_priority = state.max_priority
        else:
            self.max_priority = 1.0
            if size > 0:
                priority = self.max_priority**self.alpha
                self.tree.set(np.arange(size), np.full(size, priority))


def make_sampler(cfg: ReplayConfig) -> Sampler:
    """The sampler ``replay.sampler`` names, over ``replay.capacity_transitions`` positions."""
    if cfg.sampler == "prioritized":
        return PrioritizedSampler(
            cfg.capacity_transitions, cfg.priority_alpha, cfg.priority_beta, cfg.priority_eps
        )
    return UniformSampler()


def draw(
    store: FrameStore,
    sampler: Sampler,
    rng: np.random.Generator,
    batch: int,
    n_step: int,
    gamma: float,
) -> tuple[Sample, Positions]:
    """A mini-batch of ``batch`` stored transitions chosen by ``sampler``, with its importance
    weights, and the positions drawn (for :meth:`Sampler.update`). With ``n_step > 1`` the rows
    are n-step transitions (:meth:`FrameStore.gather_n_step`; docs/paper.md §7).

    Raises:
        ValueError: the store is empty.
    """
    if store.size == 0:
        raise ValueError("cannot sample from an empty store")
    positions, weights = sampler.sample(rng, batch, store.size)
    if n_step == 1:
        sample = store.gather(positions)
    else:
        sample = store.gather_n_step(positions, n_step, gamma)
    return dataclasses.replace(sample, weights=weights), positions
