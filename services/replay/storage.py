"""The experience store: transitions in a FIFO ring, each frame stored once, compressed.

Invariant: the store writes compressed frames and builds stacked states at sample time. A
transition is ``depth + 1`` references into a pool of frame slots (a top and a first-person blob
per slot): ``s = refs[:depth]`` and ``s' = refs[1:]``, so ``s`` and ``s'`` share ``depth - 1``
frames, and at an episode's start the first frame is referenced ``depth`` times (the rule of
:mod:`common.framestack`). Frames are reference-counted: a slot is freed when no stored transition
and no open episode uses it, so every stored transition is valid and the occupied ring positions
are the table of sampleable indices: nothing is checked per sample. Blobs are never decompressed
here.

Usage, per stream (one robot's run of episodes; any hashable key)::

    store.begin_episode(key, top0, fpv0)              # compressed blobs of the first frames
    store.append(key, top1, fpv1, action, reward, terminal=False, truncated=False)
    sample = store.sample(rng, 32)                    # blobs once each + index arrays

``terminal`` ends the episode with no bootstrap; ``truncated`` ends it but ``s'`` still
bootstraps (SPEC §2: the step limit is a truncation).
"""

from __future__ import annotations

from collections.abc import Hashable

import numpy as np
import numpy.typing as npt

from common.batch import Sample


class FrameStore:
    """Up to ``capacity`` transitions; the oldest is evicted first."""

    def __init__(self, capacity: int, depth: int = 4) -> None:
        if capacity < 1 or depth < 1:
            raise ValueError(f"capacity and depth must be >= 1, got {capacity}, {depth}")
        self.capacity = capacity
        self.depth = depth
        self.refs = np.zeros((capacity, depth + 1), dtype=np.int64)
        self.actions = np.zeros(capacity, dtype=np.uint8)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminal = np.zeros(capacity, dtype=np.bool_)
        self.ids = np.full(capacity, -1, dtype=np.int64)
        self.size = 0
        self.inserted = 0  # transitions ever inserted; the next id
        self._top: list[bytes] = []
        self._fpv: list[bytes] = []
        self._count: list[int] = []  # references to each frame slot
        self._free: list[int] = []
        self._windows: dict[Hashable, list[int]] = {}  # open episodes: their last `depth` slots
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
        self.end_episode(key)
        slot = self._new_frame(top, fpv)
        window = [slot] * self.depth
        self._hold(window)
        self._windows[key] = window

    def end_episode(self, key: Hashable) -> None:
        """Forget an open episode (its stored transitions stay)."""
        window = self._windows.pop(key, None)
        if window is not None:
            self._release(window)

    def append(
        self,
        key: Hashable,
        top: bytes,
        fpv: bytes,
        action: int,
        reward: float,
        terminal: bool,
        truncated: bool = False,
    ) -> int:
        """Store the step from the stream's last frames to (top, fpv); returns its id."""
        window = self._windows.get(key)
        if window is None:
            raise KeyError(f"stream {key!r} has no open episode: call begin_episode first")
        new = self._new_frame(top, fpv)
        pos = self.inserted % self.capacity
        if self.size == self.capacity:
            self._release(self.refs[pos])
        else:
            self.size += 1
        refs = [*window, new]
        self._hold(refs)
        self.refs[pos] = refs
        self.actions[pos] = action
        self.rewards[pos] = reward
        self.terminal[pos] = terminal
        self.ids[pos] = self.inserted
        self.inserted += 1
        self._hold([new])
        self._release([window[0]])
        self._windows[key] = [*window[1:], new]
        if terminal or truncated:
            self.end_episode(key)
        return self.inserted - 1

    # ----------------------------------------------------------------- sampling
    def gather(self, positions: npt.NDArray[np.int64]) -> Sample:
        """The transitions at ring ``positions``, each frame blob once."""
        refs = self.refs[positions]  # [B, depth + 1]
        slots, inverse = np.unique(refs, return_inverse=True)
        return Sample(
            ids=self.ids[positions].copy(),
            actions=self.actions[positions].astype(np.int64),
            rewards=self.rewards[positions].copy(),
            terminal=self.terminal[positions].copy(),
            index=inverse.reshape(refs.shape).astype(np.int64),
            top=[self._top[s] for s in slots.tolist()],
            fpv=[self._fpv[s] for s in slots.tolist()],
        )

    def sample(self, rng: np.random.Generator, batch: int) -> Sample:
        """``batch`` transitions drawn uniformly (with replacement) from those stored."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty store")
        return self.gather(rng.integers(self.size, size=batch))
