"""The statistics of Table 1 and the curves of Fig. 6 (pure numpy, no files).

Positions are 0-based indices into a run's episodes ordered by their ``episode`` field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

SUCCESS_WINDOW = 100  # "number of successes": successes among the last 100 episodes
TABLE_WINDOW = 1_000  # Table 1: the 1,000 episodes around the maximum
SCORE_AVERAGE = 1_000  # Fig. 6: "the average score of the adjacent one thousand episodes"


def trailing_sum(values: npt.ArrayLike, window: int) -> npt.NDArray[np.float64]:
    """``out[k] = sum(values[max(0, k - window + 1) : k + 1])``: fewer terms at the start."""
    x = np.asarray(values, dtype=np.float64)  # [n]
    csum = np.concatenate([[0.0], np.cumsum(x)])  # [n + 1]; csum[k] = sum(x[:k])
    k = np.arange(1, x.size + 1)
    return csum[k] - csum[np.maximum(k - window, 0)]  # type: ignore[no-any-return]


def success_counts(
    successes: Sequence[bool] | npt.NDArray[np.bool_], window: int = SUCCESS_WINDOW
) -> npt.NDArray[np.int64]:
    """Number of successes at each position ``k``: successes among positions ``k-99 .. k``."""
    return np.rint(trailing_sum(np.asarray(successes, dtype=bool), window)).astype(np.int64)


def moving_average(
    values: Sequence[float] | npt.NDArray[np.float64], window: int = SCORE_AVERAGE
) -> npt.NDArray[np.float64]:
    """Trailing mean over the last ``window`` values (over all of them before that).

    ``out[k] = mean(values[max(0, k - window + 1) : k + 1])``: the dark line of Fig. 6(a-c).
    """
    x = np.asarray(values, dtype=np.float64)
    counts = np.minimum(np.arange(1, x.size + 1), window)
    return trailing_sum(x, window) / counts


@dataclass(frozen=True)
class Table1Stats:
    """One run's row of Table 1, and where it was measured (positions, ``stop`` exclusive)."""

    max: int
    avg: float
    var: float
    peak: int  # first position where the maximum occurs
    start: int  # the averaging window is positions [start, stop)
    stop: int


def table1_stats(
    counts: Sequence[int] | npt.NDArray[np.int64], window: int = TABLE_WINDOW
) -> Table1Stats:
    """Max of the success counts; Avg and population Var over the ``window`` centred on it.

    With ``m`` the first position of the maximum and ``h = window // 2``, the window is positions
    ``[m - h, m - h + window)`` intersected with ``[0, n)``: for 1,000, ``[m - 500, m + 500)``,
    500 positions before ``m``, ``m`` itself and 499 after, fewer where the run's range clips it.
    """
    c = np.asarray(counts, dtype=np.int64)
    if c.size == 0:
        raise ValueError("no episodes: Table 1 needs at least one")
    peak = int(np.argmax(c))  # argmax returns the first occurrence
    start = max(0, peak - window // 2)
    stop = min(c.size, peak - window // 2 + window)
    around = c[start:stop].astype(np.float64)
    return Table1Stats(
        max=int(c[peak]),
        avg=float(around.mean()),
        var=float(around.var(ddof=0)),
        peak=peak,
        start=start,
        stop=stop,
    )
