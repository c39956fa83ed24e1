"""Reading the run records: ``episodes.jsonl``, ``config.toml`` and ``tfd eval --json`` files.

A run may still be written while it is read: whatever complete lines are there are used. A line
that cannot be used (not JSON, not an object, ``episode``/``success``/``score`` missing or of the
wrong type, or an unfinished last line) is reported as ``FILE:LINE: reason`` and skipped.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from common.run_record import RunPaths

MAX_WARNINGS = 20  # per file; the rest are counted in one line


class ReportError(ValueError):
    """A run or eval file that cannot be reported on; the message names the path."""


@dataclass(frozen=True)
class RunLog:
    """One run's episodes ordered by their ``episode`` field, and what the run was."""

    path: str  # the run directory as given
    name: str  # its folder name
    variant: str  # "unknown" when neither config.toml nor the episodes say
    robots: int | None
    episode: npt.NDArray[np.int64]  # [n] the ``episode`` field, ascending
    score: npt.NDArray[np.float64]  # [n] sum of all robots' rewards
    success: npt.NDArray[np.bool_]  # [n]

    @property
    def label(self) -> str:
        return f"{self.variant}, {_robots(self.robots)} ({self.name})"


@dataclass(frozen=True)
class EvalCurve:
    """One ``tfd eval --json`` result: cumulative successes after each test episode (Fig. 8)."""

    path: str
    variant: str
    robots: int | None
    cumulative: list[int]

    @property
    def label(self) -> str:
        return f"{self.variant}, {_robots(self.robots)} ({Path(self.path).stem})"


def _robots(n: int | None) -> str:
    return "? robots" if n is None else f"{n} robot{'s' * (n != 1)}"


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _finite(x: float) -> bool:
    try:
        return math.isfinite(float(x))
    except OverflowError:  # an integer too large for a float
        return False


def _problem(row: Any) -> str | None:
    """Why a decoded line is not a usable episode, or None."""
    if not isinstance(row, dict):
        return f"not a JSON object ({type(row).__name__})"
    if not _is_int(row.get("episode")) or not 0 <= row["episode"] < 2**63:
        return "'episode' missing or not an integer from 0 to 2**63 - 1"
    if not isinstance(row.get("success"), bool):
        return "'success' missing or not true/false"
    score = row.get("score")
    if isinstance(score, bool) or not isinstance(score, int | float) or not _finite(score):
        return "'score' missing or not a finite number"
    return None


def read_episodes(path: Path, warn: TextIO) -> list[dict[str, Any]]:
    """The usable rows of an ``episodes.jsonl``, stably ordered by ``episode``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ReportError(f"{path}: no such file (is this a run directory?)") from None
    except OSError as exc:
        raise ReportError(f"{path}: cannot read: {exc.strerror}") from None
    lines = data.decode("utf-8", errors="replace").split("\n")
    unfinished = lines[-1]  # text after the last newline: '' unless a writer is mid-line
    rows: list[dict[str, Any]] = []
    bad = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            reason = _problem(row)
        except (ValueError, RecursionError, OverflowError) as exc:
            reason = f"not valid JSON ({type(exc).__name__}: {exc})"
        if reason is None:
            rows.append(row)
            continue
        if number == len(lines) and unfinished:
            reason = f"unfinished last line, skipped (run still being written?): {reason}"
        bad += 1
        if bad <= MAX_WARNINGS:
            print(f"{path}:{number}: {reason}", file=warn)
    if bad > MAX_WARNINGS:
        print(f"{path}: {bad - MAX_WARNINGS} more malformed lines skipped", file=warn)
    rows.sort(key=lambda r: int(r["episode"]))
    return rows


def _run_config(run_dir: Path, warn: TextIO) -> tuple[str | None, int | None]:
    """(variant, robots) from the run's resolved ``config.toml``; None where it does not say."""
    path = RunPaths(run_dir).config
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        print(f"{path}: not used ({exc})", file=warn)
        return None, None
    world, learner = table.get("world", {}), table.get("learner", {})
    variant = learner.get("variant") if isinstance(learner, Mapping) else None
    robots = world.get("num_robots") if isinstance(world, Mapping) else None
    return (
        variant if isinstance(variant, str) else None,
        robots if _is_int(robots) else None,
    )


def read_run(run_dir: str, warn: TextIO) -> RunLog:
    """A run directory's episodes and what it ran: variant and robots from ``config.toml``,
    else robots from the episodes' ``robots`` field and variant ``"unknown"``."""
    folder = Path(run_dir)
    rows = read_episodes(RunPaths(folder).episodes, warn)
    if not rows:
        raise ReportError(f"{RunPaths(folder).episodes}: no episodes yet")
    variant, robots = _run_config(folder, warn)
    if robots is None:
        robots = next((r["robots"] for r in rows if _is_int(r.get("robots"))), None)
    return RunLog(
        path=run_dir,
        name=folder.resolve().name,
        variant=variant or "unknown",
        robots=robots,
        episode=np.array([r["episode"] for r in rows], dtype=np.int64),
        score=np.array([r["score"] for r in rows], dtype=np.float64),
        success=np.array([r["success"] for r in rows], dtype=bool),
    )


def read_eval(path: str) -> EvalCurve:
    """A ``tfd eval --json`` file; ``variant`` and ``robots`` may be missing (older files)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReportError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ReportError(f"{path}: not a tfd eval --json file ({exc})") from None
    curve = data.get("cumulative") if isinstance(data, dict) else None
    if not isinstance(curve, list) or not curve or not all(_is_int(n) for n in curve):
        raise ReportError(f"{path}: no 'cumulative' list of integers (from tfd eval --json?)")
    variant, robots = data.get("variant"), data.get("robots")
    return EvalCurve(
        path=path,
        variant=variant if isinstance(variant, str) else "unknown",
        robots=robots if _is_int(robots) else None,
        cumulative=curve,
    )
