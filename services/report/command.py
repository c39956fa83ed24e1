"""``tfd report``: read the runs and eval files, print Table 1, write it and the figures.

Every run directory and eval file that can be read is reported; one that cannot (no
``episodes.jsonl``, no episodes yet, an unreadable eval file) is named on stderr and the exit code
is 2, after the others have been reported. Nothing readable at all: exit code 2, nothing written.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from services.report.records import EvalCurve, ReportError, read_eval, read_run
from services.report.table import Summary, markdown, summarise

TABLE_FILE = "table1.md"


def _stems(names: Sequence[str]) -> list[str]:
    """File-name-safe, unique stems for the per-run figures."""
    taken: set[str] = set()
    stems = []
    for name in names:
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "run"
        stem, k = base, 1
        while stem in taken:  # "run", "run-2", ... never one already given out
            k += 1
            stem = f"{base}-{k}"
        taken.add(stem)
        stems.append(stem)
    return stems


def _write(
    summaries: list[Summary], curves: list[EvalCurve], out_dir: Path, table: str
) -> list[Path]:
    from services.report import plots  # matplotlib only when there is something to draw

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if summaries:
        (out_dir / TABLE_FILE).write_text(table, encoding="utf-8")
        written.append(out_dir / TABLE_FILE)
        for summary, stem in zip(summaries, _stems([s.log.name for s in summaries]), strict=True):
            written.append(plots.plot_training(summary, out_dir / f"fig6-{stem}.png"))
        written.append(plots.plot_success_counts([s.log for s in summaries], out_dir / "fig7.png"))
    if curves:
        written.append(plots.plot_eval(curves, out_dir / "fig8.png"))
    return written


def report(
    run_dirs: Sequence[str],
    eval_files: Sequence[str],
    out_dir: Path,
    as_json: bool,
    out: TextIO,
    err: TextIO,
) -> int:
    """Report on ``run_dirs`` (and Fig. 8 from ``eval_files``); returns the exit code."""
    failed = False
    summaries: list[Summary] = []
    for run_dir in run_dirs:
        try:
            summaries.append(summarise(read_run(run_dir, err)))
        except ReportError as exc:
            print(f"tfd report: {exc}", file=err)
            failed = True
    curves: list[EvalCurve] = []
    for eval_file in eval_files:
        try:
            curves.append(read_eval(eval_file))
        except ReportError as exc:
            print(f"tfd report: {exc}", file=err)
            failed = True
    if not summaries and not curves:
        print("tfd report: nothing to report", file=err)
        return 2
    table = markdown(summaries) if summaries else ""
    try:
        written = _write(summaries, curves, out_dir, table)
    except OSError as exc:
        print(f"tfd report: cannot write to {out_dir}: {exc}", file=err)
        return 2
    if as_json:
        out.write(json.dumps({s.log.path: s.as_dict() for s in summaries}, indent=2) + "\n")
    else:
        out.write(table)
    for path in written:
        print(f"wrote {path}", file=err)
    return 2 if failed else 0
