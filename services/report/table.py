"""Table 1 side by side with the paper's figures (docs/paper.md §6), as Markdown and as JSON."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.report.records import RunLog
from services.report.stats import Table1Stats, success_counts, table1_stats

# (variant, robots) -> (Max, Avg, Var): Table 1 of the paper (docs/paper.md §6).
PAPER_TABLE1: dict[tuple[str, int], tuple[int, float, float]] = {
    ("tfdqn", 2): (98, 89.60, 9.56),
    ("tfddqn", 2): (100, 92.67, 11.90),
    ("tfdueling", 2): (98, 90.19, 9.22),
    ("tfdqn", 3): (86, 71.63, 70.68),
    ("tfddqn", 3): (88, 79.34, 16.01),
    ("tfdueling", 3): (94, 86.73, 13.81),
    ("tfdqn", 4): (74, 61.36, 51.58),
    ("tfddqn", 4): (77, 64.85, 23.30),
    ("tfdueling", 4): (81, 70.07, 24.65),
}
PAPER_KEYS = ("max", "avg", "var")
DASH = "—"


@dataclass(frozen=True)
class Summary:
    """One run: its record and its Table 1 statistics."""

    log: RunLog
    stats: Table1Stats

    @property
    def paper(self) -> tuple[int, float, float] | None:
        if self.log.robots is None:
            return None
        return PAPER_TABLE1.get((self.log.variant, self.log.robots))

    def as_dict(self) -> dict[str, Any]:
        s, episode = self.stats, self.log.episode
        paper = self.paper
        return {
            "max": s.max,
            "avg": round(s.avg, 4),
            "var": round(s.var, 4),
            "episodes": int(episode.size),
            "successes": int(self.log.success.sum()),
            "variant": self.log.variant,
            "robots": self.log.robots,
            "max_at_episode": int(episode[s.peak]),
            "window_episodes": [int(episode[s.start]), int(episode[s.stop - 1])],
            "paper": None if paper is None else dict(zip(PAPER_KEYS, paper, strict=True)),
        }


def summarise(log: RunLog) -> Summary:
    return Summary(log, table1_stats(success_counts(log.success)))


def markdown(summaries: list[Summary]) -> str:
    """Table 1 with one row per run; ``paper`` columns are the paper's figures or a dash."""
    head = (
        "| run | variant | robots | episodes | Max | paper Max | Avg | paper Avg "
        "| Var | paper Var | Max at episode | window (episodes) |"
    )
    lines = [
        "Table 1: number of successes (successes in the last 100 episodes). Max over the run;",
        "Avg and Var (population) over the 1,000 episodes centred on the first Max.",
        "",
        head,
        "|" + "---|" * (head.count("|") - 1),
    ]
    for row in summaries:
        d = row.as_dict()
        paper = row.paper
        pmax, pavg, pvar = (DASH,) * 3 if paper is None else (
            str(paper[0]), f"{paper[1]:.2f}", f"{paper[2]:.2f}"
        )  # fmt: skip
        robots = DASH if row.log.robots is None else str(row.log.robots)
        first, last = d["window_episodes"]
        lines.append(
            f"| {row.log.name} | {row.log.variant} | {robots} | {d['episodes']} "
            f"| {d['max']} | {pmax} | {row.stats.avg:.2f} | {pavg} | {row.stats.var:.2f} | {pvar} "
            f"| {d['max_at_episode']} | {first}-{last} |"
        )
    return "\n".join(lines) + "\n"
