"""The training curves of ``tfd bench learn``: the number of successes (successes among the last
100 training episodes, ``docs/paper.md`` §6) at the end of each episode, against the run's global
environment steps (each row's ``global_step``), read from a run's ``episodes.jsonl``; one PNG
that overlays the curves of several runs (matplotlib, Agg canvas, no pyplot), so runs trained
for the same number of environment steps compare point by point; and one of several arms, each
its seeds' IQM curve in a band (the ablation's)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from services.report.stats import SUCCESS_WINDOW, success_counts

COLOURS = ("#08306b", "#cb181d", "#238b45", "#6a51a3", "#ff7f00", "#a6761d", "#e7298a", "#666666")


@dataclass(frozen=True)
class TrainingCurve:
    """One run's number of successes after each recorded episode, in recording order."""

    time_s: list[float]  # seconds of training at the episode's end
    global_step: list[int]  # the run's environment steps at the episode's end
    successes: list[int]  # successes among the last 100 episodes (fewer at the start)

    @classmethod
    def read(cls, episodes_file: Path) -> TrainingCurve:
        """The curve of an ``episodes.jsonl``; a missing file or a line without ``success``,
        ``global_step`` and ``time`` (a crash mid-write) adds nothing."""
        rows = []
        lines = episodes_file.read_text().splitlines() if episodes_file.exists() else []
        for line in lines:
            try:
                row = json.loads(line)
                rows.append((float(row["time"]), int(row["global_step"]), bool(row["success"])))
            except (ValueError, KeyError, TypeError):
                continue
        counts = success_counts([s for _, _, s in rows]).tolist()
        return cls([t for t, _, _ in rows], [g for _, g, _ in rows], counts)

    @property
    def episodes(self) -> int:
        return len(self.successes)

    def points(self, count: int = 30) -> list[tuple[float, int, int]]:
        """About ``count`` (time s, global step, successes) rows, evenly spread over the run and
        ending with its last episode: the curve as text and JSON."""
        if not self.successes:
            return []
        every = max(1, self.episodes // count)
        picked = list(range(every - 1, self.episodes, every))
        if picked[-1] != self.episodes - 1:
            picked.append(self.episodes - 1)
        return [(self.time_s[k], self.global_step[k], self.successes[k]) for k in picked]


def plot_curves(curves: dict[str, TrainingCurve], path: Path, title: str) -> Path:
    """One PNG: each labelled curve's number of successes against environment steps."""
    fig = Figure(figsize=(9, 5), layout="constrained")
    FigureCanvasAgg(fig)  # attaches the Agg canvas: no GUI backend, no global pyplot state
    ax = fig.subplots()
    for (label, curve), colour in zip(curves.items(), COLOURS * len(curves), strict=False):
        ax.plot(curve.global_step, curve.successes, color=colour, linewidth=1.2, label=label)
    ax.set_ylim(0, SUCCESS_WINDOW * 1.05)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"successes in the last {SUCCESS_WINDOW} training episodes")
    ax.set_title(title)
    ax.legend(loc="upper left")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path
