"""PNG figures in the style of the paper's Fig. 6, 7 and 8 (matplotlib, Agg canvas, no pyplot)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from services.report.records import EvalCurve, RunLog
from services.report.stats import SCORE_AVERAGE, SUCCESS_WINDOW, moving_average, success_counts
from services.report.table import Summary

LIGHT, DARK = "#a6c8e8", "#08306b"  # Fig. 6: each episode's score light, its average dark
DPI = 100


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)  # attaches the Agg canvas: no GUI backend, no global pyplot state
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _figure(size: tuple[float, float]) -> tuple[Figure, Axes]:
    fig = Figure(figsize=size, layout="constrained")
    ax: Axes = fig.subplots()
    return fig, ax


def _success_axes(ax: Axes) -> None:
    """Axes of a number-of-successes curve (Fig. 6 bottom, Fig. 7)."""
    ax.set_ylim(0, SUCCESS_WINDOW * 1.05)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"successes in the last {SUCCESS_WINDOW}")
    ax.legend(loc="upper left")


def plot_training(summary: Summary, path: Path) -> Path:
    """Fig. 6 for one run: score per episode and its moving average; the number of successes,
    with the maximum and the 1,000-episode window of Table 1 marked."""
    log, s = summary.log, summary.stats
    fig = Figure(figsize=(10, 7), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    x = log.episode
    top.plot(x, log.score, color=LIGHT, linewidth=0.6, label="score of each episode")
    top.plot(
        x, moving_average(log.score), color=DARK, linewidth=1.6,
        label=f"average of the last {SCORE_AVERAGE:,} episodes",
    )  # fmt: skip
    top.set_ylabel("score (sum over robots)")
    top.legend(loc="lower right")
    top.set_title(f"Training: {log.label}")
    counts = success_counts(log.success)
    bottom.axvspan(float(x[s.start]), float(x[s.stop - 1]), color="#dddddd", label="Avg/Var window")
    bottom.plot(x, counts, color=DARK, linewidth=1.0, label="number of successes")
    bottom.scatter([x[s.peak]], [s.max], color="#cb181d", zorder=3, label=f"Max {s.max}")
    _success_axes(bottom)
    return _save(fig, path)


def plot_success_counts(logs: list[RunLog], path: Path) -> Path:
    """Fig. 7: the number of successes of several runs on one plot."""
    fig, ax = _figure((10, 5))
    for log in logs:
        ax.plot(log.episode, success_counts(log.success), linewidth=1.0, label=log.label)
    ax.set_title("Number of successes in training")
    _success_axes(ax)
    return _save(fig, path)


def plot_eval(curves: list[EvalCurve], path: Path) -> Path:
    """Fig. 8: cumulative successes over the test episodes, one curve per ``tfd eval`` file."""
    fig, ax = _figure((8, 5))
    for curve in curves:
        episodes = np.arange(1, len(curve.cumulative) + 1)
        ax.plot(episodes, curve.cumulative, drawstyle="steps-post", label=curve.label)
    top = max((max(c.cumulative) for c in curves), default=0)
    ax.set_ylim(0, max(top, 1) * 1.05)  # a count: never below zero, even when all are 0
    ax.set_xlabel("test episode")
    ax.set_ylabel("cumulative successes")
    ax.set_title("Testing (epsilon 0.01, random start poses)")
    ax.legend(loc="upper left")
    return _save(fig, path)
