"""Policy lag: how old the weights that acted in some rows are, in versions and seconds (the
learner measures it on the rows it trains on, the replay on the chunks it receives).

Each row of a sample carries the weights version in force on the actor when its chunk was cut
(-1: none applied yet, or the local trainer, whose policy is the learner itself). For a row of
version ``v >= 0`` trained while the learner is at version ``V``, the lag is ``V - v`` versions
and ``now - published[v]`` seconds. Only versions this process published have a time: rows of
older ones (from before a restart) count in versions only. After a restart from a checkpoint
older than the actors' weights, the lag in versions can be negative; it is reported as it is.

Pure: the caller passes its clock readings. Usage::

    lag = PolicyLag()
    lag.published(version, time.monotonic())              # at every publication
    lag.observe(batch.versions, version, time.monotonic())  # for every trained batch
    figures = lag.window()                                 # every logging window; starts anew
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

KEEP_VERSIONS = 10_000  # publication times remembered: the newest this many versions


def summary(values: npt.NDArray[np.float64]) -> tuple[float, float, float]:
    """Mean, median and 95th percentile of ``values``; NaN for each when there are none."""
    if len(values) == 0:
        return math.nan, math.nan, math.nan
    p50, p95 = np.percentile(values, [50, 95])
    return float(values.mean()), float(p50), float(p95)


@dataclass(frozen=True)
class LagFigures:
    """The policy lag of one window's rows (NaN where no row was measured)."""

    rows: int  # rows with a known acting version
    timed: int  # of those, rows whose version's publication time is known
    lag_versions_mean: float = math.nan
    lag_versions_p50: float = math.nan
    lag_versions_p95: float = math.nan
    lag_s_mean: float = math.nan
    lag_s_p50: float = math.nan
    lag_s_p95: float = math.nan

    def known(self, digits: int = 3) -> dict[str, float]:
        """The measured figures by name, rounded (the keys of a ``learner.jsonl`` line)."""
        figures = asdict(self)
        del figures["rows"], figures["timed"]
        return {k: round(v, digits) for k, v in figures.items() if math.isfinite(v)}


class PolicyLag:
    """Publication times of the newest ``keep`` versions and the lag of the rows observed since
    the last :meth:`window`."""

    def __init__(self, keep: int = KEEP_VERSIONS) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.keep = keep
        self._published: dict[int, float] = {}  # version -> time, oldest publication first
        self._versions: list[npt.NDArray[np.float64]] = []
        self._seconds: list[npt.NDArray[np.float64]] = []

    def published(self, version: int, at_s: float) -> None:
        """Version ``version`` went out at ``at_s`` (a re-publication moves its time)."""
        self._published.pop(version, None)
        self._published[version] = at_s
        while len(self._published) > self.keep:
            del self._published[next(iter(self._published))]

    def observe(self, versions: npt.NDArray[np.integer], current: int, now_s: float) -> None:
        """A batch whose rows were acted by ``versions`` ([B], -1 unknown) is trained at
        ``now_s`` while the learner is at version ``current``."""
        known = np.asarray(versions, dtype=np.int64)
        known = known[known >= 0]
        if len(known) == 0:
            return
        self._versions.append((current - known).astype(np.float64))
        unique, inverse = np.unique(known, return_inverse=True)
        at = np.array([self._published.get(int(v), math.nan) for v in unique])[inverse]
        seconds = now_s - at
        self._seconds.append(seconds[np.isfinite(seconds)])

    def window(self) -> LagFigures:
        """The figures of the rows observed since the last call; starts a new window."""
        versions = np.concatenate(self._versions) if self._versions else np.zeros(0)
        seconds = np.concatenate(self._seconds) if self._seconds else np.zeros(0)
        self._versions, self._seconds = [], []
        v_mean, v_p50, v_p95 = summary(versions)
        s_mean, s_p50, s_p95 = summary(seconds)
        return LagFigures(len(versions), len(seconds), v_mean, v_p50, v_p95, s_mean, s_p50, s_p95)
