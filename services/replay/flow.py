"""The replay's pure rules of flow: how far inserts may run ahead of samples (the rate limiter),
how fresh the arriving experience is, rates over a window, and the replay's counters. No
sockets, threads or clocks: every time is passed in."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from common.policy_lag import LagFigures, PolicyLag
from common.wire import Chunk


@dataclass
class RateLimiter:
    """Reverb-style: keep ``sampled`` within ``buffer`` of ``spi * (inserted - min_size)``."""

    samples_per_insert: float  # <= 0: no ratio, only the minimum size
    min_size: int
    buffer: float

    def _excess(self, inserted: int, sampled: int) -> float:
        return self.samples_per_insert * max(inserted - self.min_size, 0) - sampled

    def can_insert(self, inserted: int, sampled: int, size: int) -> bool:
        if self.samples_per_insert <= 0 or size < self.min_size:
            return True
        return self._excess(inserted, sampled) <= self.buffer

    def samples_until_insert(self, inserted: int, sampled: int) -> float:
        """How many more sampled transitions an insert waits for (0 when it fits now)."""
        return max(self._excess(inserted, sampled) - self.buffer, 0.0)

    def can_sample(self, inserted: int, sampled: int, size: int, batch: int) -> bool:
        if size < self.min_size:
            return False
        if self.samples_per_insert <= 0:
            return True
        return self._excess(inserted, sampled) - batch >= -self.buffer


class Freshness:
    """How fresh arriving experience is: the learner's version comes with its sample requests
    (first seen then), each stored chunk's acting version with the chunk; the figures are those
    of the last stats window that had inserts. Not thread-safe: used under the replay's lock."""

    def __init__(self) -> None:
        self.lag = PolicyLag()
        self.current = -1  # the newest version the learner has asked with
        self.figures = LagFigures(0, 0)

    def learner_at(self, version: int, now_s: float) -> None:
        if version > self.current:
            self.current = version
            self.lag.published(version, now_s)

    def arrived(self, chunk: Chunk, now_s: float) -> None:
        if chunk.weights_version >= 0 and self.current >= 0:
            versions = np.full(chunk.steps, chunk.weights_version, dtype=np.int64)
            self.lag.observe(versions, self.current, now_s)

    def window(self) -> LagFigures:
        figures = self.lag.window()
        if figures.rows:
            self.figures = figures
        return self.figures


class Rate:
    """Transitions sampled per second over the last ``window_s``."""

    def __init__(self, window_s: float = 10.0) -> None:
        self.window_s = window_s
        self._points: collections.deque[tuple[float, int]] = collections.deque()

    def per_s(self, now: float, count: int) -> float:
        self._points.append((now, count))
        while len(self._points) > 2 and now - self._points[0][0] > self.window_s:
            self._points.popleft()
        then, before = self._points[0]
        return (count - before) / (now - then) if now > then else 0.0


@dataclass
class ReplayCounters:
    """What the replay counts for its stats; ``sampled`` also drives the rate limiter and is
    kept in the snapshot."""

    sampled: int = 0
    duplicates: int = 0
    throttled: int = 0  # inserts answered Throttled (not stored; the actor sends them again)
    insert_blocked_s: float = 0.0
    sample_blocked_s: float = 0.0
    refused_by_reason: collections.Counter[str] = field(default_factory=collections.Counter)
