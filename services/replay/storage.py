"""The experience store: transitions in a FIFO ring, each frame stored once, compressed.

Invariant: the store writes compressed frames and builds stacked states at sample time. With
``F = frame_stack``, a transition is ``F + 1`` references into a pool of frame slots (a top and a
first-person blob per slot): ``s = refs[:F]`` and ``s' = refs[1:]``, so ``s`` and ``s'`` share
``F - 1`` frames, and at an episode's start the first frame is referenced ``F`` times (the rule of
:mod:`common.framestack`). Frames are reference-counted: a slot is freed when no stored transition
and no open episode uses it, so every stored transition is valid and the occupied ring positions
are the table of sampleable indices: nothing is checked per sample. Blobs are never decompressed
here.

Usage, per stream (one robot's run of episodes; any hashable key)::

    store.begin_episode(key, top0, fpv0)              # compressed blobs of the first frames
    store.append(key, RobotStep(robot, top1, fpv1, action, reward))  # returns the id
    sample = store.gather(positions)                  # blobs once each + index arrays

A step's ``terminal`` ends the episode with no bootstrap; ``truncated`` ends it but ``s'`` still
bootstraps (docs/paper.md §2: the step limit is a truncation). The ring positions to gather come
from a sampler (:mod:`services.replay.sampler`). :meth:`FrameStore.state` and
:meth:`FrameStore.restore` carry everything the store holds across a restart.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from common.framestack import FRAME_STACK
from common.transition import RobotStep
from common.wire import Chunk, Sample
from services.replay.duplicates import DuplicateFilter, SeenRow, StaleChunkError, Verdict

RING_ARRAYS = ("refs", "actions", "rewards", "terminal", "ids", "next_ids", "versions")


@dataclass(frozen=True)
class StoreState:
    """Everything a :class:`FrameStore` holds: its ring arrays, frame slots and open streams.

    A stream key is whatever the store was given (an ``(actor, incarnation, robot)`` tuple for
    chunks).
    """

    capacity: int
    frame_stack: int
    size: int  # transitions stored
    inserted: int  # transitions ever inserted
    frame_bytes: int  # compressed bytes of the frames held
    refs: npt.NDArray[np.int64]  # [capacity, frame_stack + 1] frame slots of s and s'
    actions: npt.NDArray[np.uint8]  # [capacity]
    rewards: npt.NDArray[np.float32]  # [capacity]
    terminal: npt.NDArray[np.bool_]  # [capacity]
    ids: npt.NDArray[np.int64]  # [capacity] transition id at each position, -1 if empty
    next_ids: npt.NDArray[np.int64]  # [capacity] the stream's next transition, -1 if none
    versions: npt.NDArray[np.int32]  # [capacity] weights version that acted, -1 if unknown
    top: list[bytes]  # [slots] frame blobs, b"" in a free slot
    fpv: list[bytes]  # [slots]
    count: list[int]  # [slots] references to each slot
    free: list[int]  # free slots
    windows: dict[Hashable, list[int]]  # open episodes: their last `frame_stack` slots
    last: dict[Hashable, int]  # open episodes: id of their latest transition
    streams: dict[Hashable, tuple[int, int]]  # chunked streams: (episode, next step)
    # the duplicate filter (services.replay.duplicates): one row per actor incarnation, each
    # actor's least recently used first: (actor, incarnation, floor, high, missing seqs)
    seen: list[SeenRow]


def _copied(array: npt.NDArray[Any], into: npt.NDArray[Any] | None) -> npt.NDArray[Any]:
    if into is None or into.shape != array.shape or into.dtype != array.dtype:
        return array.copy()
    np.copyto(into, array)
    return into


class FrameStore:
    """Up to ``capacity`` transitions; the oldest is evicted first."""

    def __init__(self, capacity: int, frame_stack: int = FRAME_STACK) -> None:
        if capacity < 1 or frame_stack < 1:
            raise ValueError(
                f"capacity and frame_stack must be >= 1, got {capacity}, {frame_stack}"
            )
        self.capacity = capacity
        self.frame_stack = frame_stack
        self.refs = np.zeros((capacity, frame_stack + 1), dtype=np.int64)
        self.actions = np.zeros(capacity, dtype=np.uint8)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminal = np.zeros(capacity, dtype=np.bool_)
        self.ids = np.full(capacity, -1, dtype=np.int64)
        self.next_ids = np.full(capacity, -1, dtype=np.int64)  # the stream's next transition
        self.versions = np.full(capacity, -1, dtype=np.int32)  # weights that acted; -1 unknown
        self.size = 0
        self.inserted = 0  # transitions ever inserted; the next id
        self._top: list[bytes] = []
        self._fpv: list[bytes] = []
        self._count: list[int] = []  # references to each frame slot
        self._free: list[int] = []
        self._windows: dict[
            Hashable, list[int]
        ] = {}  # open episodes: their last `frame_stack` slots
        self._last: dict[Hashable, int] = {}  # open episodes: id of their latest transition
        self._streams: dict[Hashable, tuple[int, int]] = {}  # chunked stream: (episode, next step)
        self._seen = DuplicateFilter()  # stored (actor, incarnation, seq) names
        self.frame_bytes = 0  # compressed bytes of the frames held

    # ----------------------------------------------------------------- frames
    def _new_frame(self, top: bytes, fpv: bytes) -> int:
        if self._free:
            slot = self._free.pop()
            self._top[slot], self._fpv[slot], self._count[slot] = top, fpv, 0
        else:
            slot = len(self._top)
            self._top.append(top)
            self._fpv.append(fpv)
            self._count.append(0)
        self.frame_bytes += len(top) + len(fpv)
        return slot

    def _release(self, slots: npt.ArrayLike) -> None:
        for slot in np.asarray(slots, dtype=np.int64).tolist():
            self._count[slot] -= 1
            if self._count[slot] == 0:
                self.frame_bytes -= len(self._top[slot]) + len(self._fpv[slot])
                self._top[slot] = self._fpv[slot] = b""
                self._free.append(slot)

    def _hold(self, slots: list[int]) -> None:
        for slot in slots:
            self._count[slot] += 1

    @property
    def frames_held(self) -> int:
        return len(self._top) - len(self._free)

    # ----------------------------------------------------------------- episodes
    def begin_episode(self, key: Hashable, top: bytes, fpv: bytes) -> None:
        """Start (or restart) stream ``key`` with its first frames."""
        self._begin_from(key, [top], [fpv])

    def _begin_from(self, key: Hashable, tops: list[bytes], fpvs: list[bytes]) -> None:
        """Open stream ``key`` from its last ``1..F`` frames (oldest first); with fewer than ``F``
        the first is the episode's start and is repeated, as the stack rule says."""
        if not 1 <= len(tops) <= self.frame_stack:
            raise ValueError(f"a stream opens from 1 to {self.frame_stack} frames, got {len(tops)}")
        self.end_episode(key)
        slots = [self._new_frame(t, f) for t, f in zip(tops, fpvs, strict=True)]
        window = [slots[max(j, 0)] for j in range(len(slots) - self.frame_stack, len(slots))]
        self._hold(window)
        self._windows[key] = window

    def end_episode(self, key: Hashable) -> None:
        """Forget an open episode (its stored transitions stay)."""
        window = self._windows.pop(key, None)
        self._last.pop(key, None)
        if window is not None:
            self._release(window)

    def append(self, key: Hashable, step: RobotStep, version: int = -1) -> int:
        """Store ``step`` of stream ``key``, from the stream's last frames to the step's frames;
        returns its id. ``step.robot`` is not looked at: ``key`` names the stream. ``version`` is
        the weights version that chose the action (-1: unknown, as for the local trainer, whose
        policy is the learner itself)."""
        window = self._windows.get(key)
        if window is None:
            raise KeyError(f"stream {key!r} has no open episode: call begin_episode first")
        new = self._new_frame(step.top, step.fpv)
        pos = self.inserted % self.capacity
        if self.size == self.capacity:
            self._release(self.refs[pos])
        else:
            self.size += 1
        refs = [*window, new]
        self._hold(refs)
        self.refs[pos] = refs
        self.actions[pos] = step.action
        self.rewards[pos] = step.reward
        self.terminal[pos] = step.terminal
        self.ids[pos] = self.inserted
        self.next_ids[pos] = -1
        self.versions[pos] = version
        previous = self.position(self._last.get(key, -1))
        if previous is not None:
            self.next_ids[previous] = self.inserted
        self._last[key] = self.inserted
        self.inserted += 1
        self._hold([new])
        self._release([window[0]])
        self._windows[key] = [*window[1:], new]
        if step.ends_episode:
            self.end_episode(key)
        return self.inserted - 1

    # ----------------------------------------------------------------- chunks
    def insert_chunk(self, chunk: Chunk) -> list[int] | None:
        """Store a chunk's transitions; ``None`` if this (actor, incarnation, seq) was stored.

        A chunk that continues its stream (``(actor, incarnation, robot)``) where the store left
        it reuses the frames it holds; otherwise (first chunk, a gap, a restart) its context
        frames open the stream. Every transition keeps the chunk's ``weights_version``.

        Raises:
            StaleChunkError: the chunk is below its incarnation's duplicate window (nothing stored).
        """
        verdict = self.verdict(chunk)
        if verdict == "duplicate":
            return None
        if verdict == "stale":
            raise StaleChunkError(
                f"chunk {chunk.seq} of actor {chunk.actor} incarnation {chunk.incarnation:#x} is "
                "below the duplicate filter's window: whether it is stored cannot be told"
            )
        key = (chunk.actor, chunk.incarnation, chunk.robot)
        ctx = chunk.context
        if self._streams.get(key) != (chunk.episode, chunk.first_step) or key not in self._windows:
            self._begin_from(key, chunk.top[:ctx], chunk.fpv[:ctx])
        last = chunk.steps - 1
        steps = (
            RobotStep(
                chunk.robot, chunk.top[ctx + k], chunk.fpv[ctx + k], int(chunk.actions[k]),
                float(chunk.rewards[k]), bool(chunk.terminal[k]), k == last and chunk.truncated,
            )
            for k in range(chunk.steps)
        )  # fmt: skip
        ids = [self.append(key, step, chunk.weights_version) for step in steps]
        if chunk.ends_episode:
            self._streams.pop(key, None)
        else:
            self._streams[key] = (chunk.episode, chunk.first_step + chunk.steps)
        for incarnation in self._seen.add(chunk.actor, chunk.incarnation, chunk.seq):
            self._end_streams(chunk.actor, incarnation)
        return ids

    def verdict(self, chunk: Chunk) -> Verdict:
        """What :meth:`insert_chunk` makes of ``chunk``: ``"new"`` (stored), ``"duplicate"`` or
        ``"stale"`` (refused), by the duplicate filter (:mod:`services.replay.duplicates`)."""
        return self._seen.verdict(chunk.actor, chunk.incarnation, chunk.seq)

    @property
    def open_streams(self) -> list[Hashable]:
        """The keys of the streams holding frames for a next chunk or step."""
        return list(self._windows.keys() | self._streams.keys())

    def close_stream(self, key: Hashable) -> None:
        """Close stream ``key``: its last frames are freed (its stored transitions stay); a later
        chunk of it opens it again from its own context frames."""
        self.end_episode(key)
        self._streams.pop(key, None)

    def _end_streams(self, actor: int, incarnation: int) -> None:
        """Close the open streams of an incarnation the filter forgot (their frames go)."""
        held = self._windows.keys() | self._streams.keys()
        for key in [k for k in held if isinstance(k, tuple) and k[:2] == (actor, incarnation)]:
            self.close_stream(key)

    def position(self, transition_id: int) -> int | None:
        """Ring position of a transition id, or ``None`` if it has been evicted."""
        pos = transition_id % self.capacity
        return pos if transition_id >= 0 and self.ids[pos] == transition_id else None

    # ----------------------------------------------------------------- state
    def state(self, into: dict[str, npt.NDArray[Any]] | None = None) -> StoreState:
        """A copy of everything the store holds (the blobs themselves are shared: immutable, so
        a shallow copy of their lists is enough). With ``into`` (:meth:`state_buffers`, made
        outside the caller's lock) the ring arrays are copied into memory already there."""
        into = into or {}
        ring = {name: _copied(getattr(self, name), into.get(name)) for name in RING_ARRAYS}
        return StoreState(
            capacity=self.capacity, frame_stack=self.frame_stack, size=self.size,
            inserted=self.inserted, frame_bytes=self.frame_bytes, **ring,
            top=list(self._top), fpv=list(self._fpv),
            count=list(self._count), free=list(self._free),
            windows={k: list(v) for k, v in self._windows.items()}, last=dict(self._last),
            streams=dict(self._streams),
            seen=self._seen.rows(),
        )  # fmt: skip

    def state_buffers(self) -> dict[str, npt.NDArray[Any]]:
        """Ring arrays for one :meth:`state` copy, allocated and touched now: the replay calls
        this outside its lock (nothing of the store's content is read), so the copy under the
        lock costs a memcpy, not the page faults of fresh memory (tens of milliseconds for
        400,000 transitions)."""
        return {name: np.ones_like(getattr(self, name)) for name in RING_ARRAYS}

    def restore(self, state: StoreState) -> None:
        """Replace everything the store holds by (a copy of) ``state``.

        Raises:
            ValueError: ``state`` is of a store of another capacity or frame_stack, or its arrays or
                frame slots do not fit together.
        """
        if (state.capacity, state.frame_stack) != (self.capacity, self.frame_stack):
            raise ValueError(
                f"state of a store of capacity {state.capacity}, frame_stack {state.frame_stack}; "
                f"this one has {self.capacity}, {self.frame_stack}"
            )
        for name in RING_ARRAYS:
            got, want = getattr(state, name), getattr(self, name)
            if got.shape != want.shape or got.dtype != want.dtype:
                raise ValueError(
                    f"{name}: {got.dtype} {got.shape}, expected {want.dtype} {want.shape}"
                )
        if not len(state.top) == len(state.fpv) == len(state.count):
            raise ValueError("top, fpv and count must hold one entry per frame slot")
        for name in RING_ARRAYS:
            setattr(self, name, getattr(state, name).copy())
        self.size, self.inserted, self.frame_bytes = state.size, state.inserted, state.frame_bytes
        self._top, self._fpv = list(state.top), list(state.fpv)
        self._count, self._free = list(state.count), list(state.free)
        self._windows = {k: list(v) for k, v in state.windows.items()}
        self._last, self._streams = dict(state.last), dict(state.streams)
        self._seen = DuplicateFilter(state.seen)

    # ----------------------------------------------------------------- sampling
    def gather(self, positions: npt.NDArray[np.int64]) -> Sample:
        """The transitions at ring ``positions``, each frame blob once, with the weights version
        that acted in each."""
        refs = self.refs[positions]  # [B, frame_stack + 1]
        slots, inverse = np.unique(refs, return_inverse=True)
        return Sample(
            ids=self.ids[positions].copy(),
            actions=self.actions[positions].astype(np.int64),
            rewards=self.rewards[positions].copy(),
            terminal=self.terminal[positions].copy(),
            index=inverse.reshape(refs.shape).astype(np.int64),
            versions=self.versions[positions].copy(),
            top=[self._top[s] for s in slots.tolist()],
            fpv=[self._fpv[s] for s in slots.tolist()],
        )

    def gather_n_step(self, positions: npt.NDArray[np.int64], n: int, gamma: float) -> Sample:
        """n-step transitions from ``positions``: rewards ``sum_k gamma**k r[t+k]`` along the
        stream's links, stopping at a terminal step, the episode's end or a gap (a shorter
        window); ``discounts`` is ``gamma**m`` (0 after a terminal step) and ``s'`` is the state
        after the window's last step. A row's version is that of its first transition."""
        last = positions.astype(np.int64).copy()
        returns = self.rewards[last].astype(np.float64)
        open_ = ~self.terminal[last]
        discounts = np.where(open_, gamma, 0.0)
        for k in range(1, n):
            nxt = self.next_ids[last]
            nxt_pos = np.where(nxt >= 0, nxt, 0) % self.capacity
            step = open_ & (nxt >= 0) & (self.ids[nxt_pos] == nxt)
            returns[step] += gamma**k * self.rewards[nxt_pos[step]]
            last[step] = nxt_pos[step]
            ends = step & self.terminal[nxt_pos]
            discounts[step] = np.where(ends[step], 0.0, gamma ** (k + 1))
            open_ = step & ~ends
        first = self.gather(positions)
        refs = np.concatenate([self.refs[positions, :-1], self.refs[last, 1:]], axis=1)
        slots, inverse = np.unique(refs, return_inverse=True)
        index = inverse.reshape(refs.shape).astype(np.int64)
        return Sample(
            ids=first.ids, actions=first.actions, rewards=returns.astype(np.float32),
            terminal=discounts == 0.0, index=index[:, : self.frame_stack + 1],
            top=[self._top[s] for s in slots.tolist()], fpv=[self._fpv[s] for s in slots.tolist()],
            next_index=index[:, self.frame_stack :], discounts=discounts.astype(np.float32),
            versions=first.versions,
        )  # fmt: skip
