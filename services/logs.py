"""``tfd logs``: a run's service logs without knowing the run folder's layout.

Every service that ``tfd up`` or ``tfd join`` starts writes ``runs/<run>/logs/<service>.log``;
supervisord writes ``runs/<run>/supervisord.log``. One service's log is printed as it is; all
of them are interleaved by time: each line that starts with a log time stamp
(``2026-01-02 03:04:05,678``, the format of every service's and of supervisord's lines) sorts
by it, and a line without one (a traceback, an actor's final counters) stays after the line
before it in its own file. Each line is prefixed with its service's name. ``-f`` then prints
what is appended, as it comes, taking in the logs of services that start later.

Example::

    list(interleave({"a": ["2026-01-01 00:00:02,000 x"], "b": ["2026-01-01 00:00:01,000 y"]}))
    # ['b | 2026-01-01 00:00:01,000 y', 'a | 2026-01-01 00:00:02,000 x']
"""

from __future__ import annotations

import heapq
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

from common.run_record import RunPaths

STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")
SUPERVISORD = "supervisord"


class LogFollower:
    """The whole lines appended to a file since it was opened (or since ``offset``)."""

    def __init__(self, path: Path, offset: int | None = None) -> None:
        self.path = path
        if offset is None:
            offset = path.stat().st_size if path.exists() else 0
        self.offset = offset
        self._partial = b""

    def lines(self) -> list[str]:
        if not self.path.exists():
            return []
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = f.read()
        self.offset += len(data)
        *done, self._partial = (self._partial + data).split(b"\n")
        return [line.decode(errors="replace") for line in done]


def log_files(paths: RunPaths) -> dict[str, Path]:
    """Every log of the run this host holds, by service name (``supervisord`` for its own)."""
    out = {p.stem: p for p in sorted(paths.logs.glob("*.log"))} if paths.logs.is_dir() else {}
    supervisord = paths.supervisord_log
    if supervisord.exists():
        out[SUPERVISORD] = supervisord
    return out


def _keyed(name: str, lines: Iterable[str]) -> Iterator[tuple[str, str, str]]:
    """``(stamp, name, line)``: a line without a stamp takes the one before it in its file."""
    stamp = ""
    for line in lines:
        if m := STAMP.match(line):
            stamp = m[1]
        yield stamp, name, line


def interleave(sources: dict[str, Iterable[str]]) -> Iterator[str]:
    """Every source's lines, merged by time stamp, each as ``name | line``."""
    width = max((len(n) for n in sources), default=0)
    merged = heapq.merge(*(_keyed(n, lines) for n, lines in sources.items()), key=lambda k: k[0])
    for _, name, line in merged:
        yield f"{name:<{width}} | {line}"


def read_lines(path: Path) -> Iterator[str]:
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            yield line.rstrip("\n")
