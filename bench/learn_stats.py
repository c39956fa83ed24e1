"""The statistics of ``tfd bench learn --ablation``, as deep-RL papers report few-seed results
(Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"):

- the **interquartile mean** (IQM) over seeds: the mean of the middle half, a quarter of the
  sorted values cut at each end (``int(n / 4)`` of them, SciPy's ``trim_mean(x, 0.25)``; with 3
  seeds nothing is cut, so it is the mean), robust to one lucky or unlucky seed and less wasteful
  than the median;
- its **95 % bootstrap interval**: the IQM of :data:`RESAMPLES` resamples of the seeds with
  replacement, their 2.5th and 97.5th percentiles (no interpolation, so a value never reached,
  infinite, stays an end of the interval instead of becoming NaN); the resampling is seeded, so
  a table is reproducible from its runs;
- the **env steps to a success level**: the first environment step at which the rolling training
  successes (successes among the last 100 training episodes, fewer at the start) reach a level,
  infinite when a run never does.

A training curve on a common grid of env steps (:func:`on_grid`) holds, at each step, the count
of the last episode that ended by then, so curves of runs whose episodes end at different steps
are compared, and banded, point by point.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bench.learn_curves import COLOURS, TrainingCurve
from services.report.stats import SUCCESS_WINDOW

RESAMPLES = 2000
LEVELS = (20, 80)  # rolling training successes of the targets, of the last 100 episodes
F64 = npt.NDArray[np.float64]


def iqm(values: Sequence[float] | F64) -> float:
    """The interquartile mean: ``int(n / 4)`` values cut at each end of the sorted ``values``,
    the rest averaged (infinite when one of those left is)."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    if x.size == 0:
        return math.nan
    cut = x.size // 4
    kept = x[cut : x.size - cut]
    return float(np.inf) if np.isinf(kept).any() else float(kept.mean())


def bootstrap_ci(
    values: Sequence[float], level: float = 0.95, resamples: int = RESAMPLES, seed: int = 0
) -> tuple[float, float]:
    """The ``level`` percentile interval of the IQM of ``resamples`` resamples of ``values``."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, x.size, size=(resamples, x.size))
    stats = np.array([iqm(x[row]) for row in picks])
    tail = (1 - level) / 2
    low, high = np.quantile(stats, [tail, 1 - tail], method="inverted_cdf")
    return float(low), float(high)


def steps_to(curve: TrainingCurve, level: int) -> float:
    """The env step of the first episode end at which ``curve``'s rolling successes reach
    ``level``; infinite when they never do."""
    for step, count in zip(curve.global_step, curve.successes, strict=True):
        if count >= level:
            return float(step)
    return math.inf


def on_grid(curve: TrainingCurve, grid: F64) -> F64:
    """The rolling successes at each step of ``grid``: those of the last episode that ended at or
    before it (0 before the first)."""
    steps = np.asarray(curve.global_step, dtype=np.float64)
    counts = np.asarray([0, *curve.successes], dtype=np.float64)
    return counts[np.searchsorted(steps, grid, side="right")]


def band(curves: Sequence[TrainingCurve], grid: F64, seed: int = 0) -> tuple[F64, F64, F64]:
    """Point by point over ``grid``: the IQM of the curves and its 95 % bootstrap interval."""
    table = np.stack([on_grid(c, grid) for c in curves])  # [seeds, grid]
    mid = np.array([iqm(col) for col in table.T])
    ends = np.array([bootstrap_ci(list(col), seed=seed, resamples=500) for col in table.T])
    return mid, ends[:, 0], ends[:, 1]


def summary(successes: Sequence[int], curves: Sequence[TrainingCurve]) -> dict[str, object]:
    """One arm's figures over its seeds: IQM and interval of the greedy test successes, and of
    the env steps to each of :data:`LEVELS` (per seed too; None: never reached)."""
    out: dict[str, object] = {"seeds": len(successes), "greedy": list(successes)}
    out["greedy_iqm"] = iqm(successes)
    out["greedy_ci95"] = bootstrap_ci(successes)
    for level in LEVELS:
        reached = [steps_to(c, level) for c in curves]
        out[f"steps_to_{level}"] = [None if math.isinf(s) else int(s) for s in reached]
        out[f"steps_to_{level}_iqm"] = _finite(iqm(reached))
        out[f"steps_to_{level}_ci95"] = tuple(_finite(v) for v in bootstrap_ci(reached))
    return out


def _finite(x: float) -> float | None:
    """JSON has no infinity: None means never reached."""
    return None if math.isinf(x) else x


def plot_bands(
    curves: Mapping[str, Sequence[TrainingCurve]], path: Path, title: str, steps: int
) -> Path:
    """One PNG: per label, the IQM over its seeds' curves and the 95 % bootstrap band
    (:func:`band`), on a grid of env steps up to ``steps``."""
    fig = Figure(figsize=(9, 5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    grid = np.linspace(0, steps, 101)
    for (label, runs), colour in zip(curves.items(), COLOURS * len(curves), strict=False):
        mid, low, high = band(runs, grid)
        ax.fill_between(grid, low, high, color=colour, alpha=0.15, linewidth=0)
        ax.plot(grid, mid, color=colour, linewidth=1.4, label=label)
    for level in (20, 80):
        ax.axhline(level, color="#999999", linewidth=0.6, linestyle=":")
    ax.set_ylim(0, SUCCESS_WINDOW * 1.05)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"successes in the last {SUCCESS_WINDOW} training episodes")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path
