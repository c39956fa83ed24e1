"""``tfd bench docs``: docs/benchmarks.md, generated from the bench results kept in bench/results/.

A figure in the docs is data: each file of ``bench/results/`` is the ``--json`` output of one
bench run, led by its ``meta`` block (``bench.harness.run_meta``: commit, host, CPU, cores,
torch, UTC date, command line, note), and named ``<bench>-<date>-<commit>.json`` (``-2``, ``-3``
... for a second run of one day and commit). This command writes one table per bench, a row per
run with the figures that matter, its command, commit, machine and date, so the page never
holds a figure without its source. ``--add FILE`` keeps a new run under its name; ``--check``
says whether the page is what the results make (the test suite holds it to that).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench import docs_tables

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
PAGE = REPO / "docs" / "benchmarks.md"
META_KEYS = ("commit", "host", "cpu", "cpu_flags", "cores", "torch", "date", "command")


class ResultError(ValueError):
    """A result file that cannot be cited: not JSON, no ``meta`` block, a wrong name."""


@dataclass(frozen=True)
class Result:
    """One kept bench run: its file, its meta block, its figures."""

    path: Path
    meta: Mapping[str, Any]
    data: Mapping[str, Any]

    @property
    def bench(self) -> str:
        return bench_of(str(self.meta["command"]))


def bench_of(command: str) -> str:
    """The bench a ``tfd bench ...`` command line ran: its name, ``e2e-hosts`` for ``e2e
    --hosts``, ``e2e-engine`` for ``e2e --engine ray`` and ``learn-ablation`` for ``learn
    --ablation`` (their figures differ)."""
    words = shlex.split(command)
    if words[:2] != ["tfd", "bench"] or len(words) < 3:
        raise ValueError(f"not a `tfd bench` command line: {command!r}")
    name = words[2]
    if name == "e2e" and any(w == "--hosts" or w.startswith("--hosts=") for w in words):
        return "e2e-hosts"
    if name == "e2e" and any(w == "--engine" or w.startswith("--engine=") for w in words):
        return "e2e-engine"
    if name == "learn" and "--ablation" in words:
        return "learn-ablation"
    return name


def stem_of(meta: Mapping[str, Any]) -> str:
    """A run's file name without its counter and ``.json``: ``<bench>-<date>-<commit>``."""
    commit = re.sub(r"[^\w.-]", "_", str(meta["commit"]))
    return f"{bench_of(meta['command'])}-{str(meta['date'])[:10]}-{commit}"


def parse_result(path: Path) -> Result:
    """The run whose ``--json`` output is ``path``, whatever the file's name.

    Raises:
        ResultError: not a JSON object, or no ``meta`` object with every key of
            :data:`META_KEYS` and a ``tfd bench`` command line.
    """
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultError(f"{path}: not a readable JSON file ({exc})") from exc
    meta = data.get("meta") if isinstance(data, dict) else None
    if not isinstance(meta, dict):
        raise ResultError(
            f"{path}: no `meta` block; a kept result is a bench's --json output, which starts "
            "with one (commit, host, CPU, date, command)"
        )
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise ResultError(f"{path}: its `meta` block lacks {', '.join(missing)}")
    try:
        bench_of(str(meta["command"]))
    except ValueError as exc:
        raise ResultError(f"{path}: meta.command: {exc}") from exc
    return Result(path, meta, {k: v for k, v in data.items() if k != "meta"})


def read_result(path: Path) -> Result:
    """The run kept in ``path``, which must be named as its meta makes it (:func:`stem_of`,
    with a counter from 2 on for a second run of one day and commit).

    Raises:
        ResultError: what :func:`parse_result` raises, or another name.
    """
    result = parse_result(path)
    stem, counter = stem_of(result.meta), path.stem.rpartition("-")[2]
    numbered = path.stem == f"{stem}-{counter}" and counter.isdigit() and int(counter) >= 2
    if path.suffix != ".json" or not (path.stem == stem or numbered):
        raise ResultError(f"{path}: named {path.name}, but its meta makes it {stem}.json")
    return result


def read_results(folder: Path) -> list[Result]:
    """Every ``*.json`` of ``folder``, oldest run first (then by name)."""
    results = [read_result(p) for p in sorted(folder.glob("*.json"))]
    return sorted(results, key=lambda r: (str(r.meta["date"]), r.path.name))


def add(path: Path, folder: Path) -> Path:
    """Copy the result ``path`` into ``folder`` under the name its meta makes, with the first
    free counter; the new path."""
    stem = stem_of(parse_result(path).meta)
    target, n = folder / f"{stem}.json", 1
    while target.exists():
        n += 1
        target = folder / f"{stem}-{n}.json"
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, target)
    return target


def render(results: Iterable[Result], relative_to: Path = PAGE.parent) -> str:
    """docs/benchmarks.md: the page's head, then one section per bench with results, in the
    order of :data:`bench.docs_tables.TABLES`, then the machines.

    Raises:
        ResultError: a result of a bench that has no table.
    """
    by_bench: dict[str, list[Result]] = {}
    for r in results:
        if r.bench not in docs_tables.TABLES:
            raise ResultError(f"{r.path}: no table for `{r.bench}` in bench/docs_tables.py")
        by_bench.setdefault(r.bench, []).append(r)
    lines = list(docs_tables.HEAD)
    machines: list[str] = []
    for bench, table in docs_tables.TABLES.items():
        if bench not in by_bench:
            continue
        lines += ["", f"## `tfd bench {bench.replace('-', ' --')}`", "", table.about, ""]
        lines += _table(by_bench[bench], table.figures, relative_to)
        notes = [(r, r.meta["note"]) for r in by_bench[bench] if r.meta.get("note")]
        if notes:
            lines.append("")
            lines += [f"- {_link(r, relative_to)}: {note}" for r, note in notes]
        for r in by_bench[bench]:
            line = f"- `{r.meta['host']}`: {docs_tables.machine(r.meta)}"
            machines += [] if line in machines else [line]
    lines += ["", "## Machines", "", *machines]
    return "\n".join(lines) + "\n"


def _link(r: Result, relative_to: Path) -> str:
    return f"[{r.path.stem}]({Path(os.path.relpath(r.path.resolve(), relative_to)).as_posix()})"


def _table(
    results: list[Result],
    figures: Callable[[Mapping[str, Any]], list[tuple[str, str]]],
    relative_to: Path,
) -> list[str]:
    rows = [dict(figures(r.data)) for r in results]
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    head = ["run", "date", "commit", "machine", *columns, "command"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r, row in zip(results, rows, strict=True):
        cells = [
            _link(r, relative_to), str(r.meta["date"])[:10], f"`{r.meta['commit']}`",
            f"`{r.meta['host']}`", *(row.get(c, "—") for c in columns),
            f"`{shown_command(str(r.meta['command']))}`",
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def shown_command(command: str) -> str:
    """``command`` less its ``--note TEXT`` (the note is listed under the table)."""
    words, shown = shlex.split(command), []
    skip = False
    for word in words:
        if skip:
            skip = False
        elif word == "--note":
            skip = True
        elif not word.startswith("--note="):
            shown.append(word)
    return shlex.join(shown)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--add", type=Path, nargs="+", metavar="FILE", default=[],
        help="keep these --json outputs in the results folder first, each under the name its "
        "meta block makes",
    )  # fmt: skip
    parser.add_argument(
        "--check", action="store_true",
        help="write nothing: exit 1 if the page is not what the results make",
    )  # fmt: skip
    parser.add_argument(
        "--results", type=Path, default=RESULTS, help=f"the results folder ({RESULTS})"
    )
    parser.add_argument("--out", type=Path, default=PAGE, help=f"the page to write ({PAGE})")


def run(args: argparse.Namespace) -> int:
    try:
        for path in args.add:
            print(f"kept {add(path, args.results)}", file=sys.stderr)
        page = render(read_results(args.results), args.out.resolve().parent)
    except ResultError as exc:
        print(f"tfd bench docs: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if not args.out.exists() or args.out.read_text() != page:
            print(
                f"tfd bench docs: {args.out} is not what {args.results} makes; run `tfd bench "
                "docs` and commit the page",
                file=sys.stderr,
            )
            return 1
        return 0
    args.out.write_text(page)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
