"""``tfd report``: read RUN_DIR/episodes.jsonl (and RUN_DIR/config.toml for the variant and the
robots) of each run, print Table 1 as Markdown beside the paper's figures, and write it with the
PNG figures to --out. Works on a run that is still going.

Every run directory and eval file that can be read is reported; one that cannot (no
``episodes.jsonl``, no episodes yet, an unreadable eval file) is named on stderr and the exit code
is 2, after the others have been reported. Nothing readable at all: exit code 2, nothing written.
A malformed line of episodes.jsonl (also an unfinished last line of a run still being written) is
reported as FILE:LINE and skipped.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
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


EPILOG = """\
Definitions (docs/paper.md §6). Episodes are ordered by their `episode` field; k is a 0-based
position.
  number of successes at k: successful episodes among positions k-99 .. k (fewer at the start).
  Max: its largest value over the run.
  Avg, Var: mean and population variance (ddof 0) of the number of successes over the 1,000
    episodes centred on the FIRST position m of Max: positions [m-500, m+500) intersected with
    the run's range [0, n) (500 before m, m itself, 499 after).
Written to --out: table1.md (Table 1, one row per run, beside the paper's figures where the paper
has that variant and robot count), fig6-<run>.png per run (score per episode and its trailing
1,000-episode average; the number of successes with the Avg/Var window shaded), fig7.png (every
run's number of successes), fig8.png (cumulative test successes from each --eval file).
Example: tfd report runs/paper-3-* --out report/ --eval eval-tfdueling.json eval-tfddqn.json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("runs", nargs="*", metavar="RUN_DIR", help="run directories (runs/<run>)")
    parser.add_argument(
        "--out", type=Path, default=Path("report"), metavar="DIR",
        help="folder for table1.md and the figures (default: report/, created)",
    )  # fmt: skip
    parser.add_argument(
        "--json", action="store_true",
        help='print {RUN_DIR: {"max", "avg", "var", "episodes", ...}} instead of the table',
    )  # fmt: skip
    parser.add_argument(
        "--eval", nargs="+", default=[], metavar="FILE.json",
        help="tfd eval --json outputs for Fig. 8 (give them after the run directories)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    if not args.runs and not args.eval:
        print("tfd report: give at least one RUN_DIR or --eval FILE", file=sys.stderr)
        return 2
    return report(args.runs, args.eval, args.out, args.json, sys.stdout, sys.stderr)
