"""A service that cannot start says why, where the user looks: crash loops, named.

supervisord restarts a service that exits; it marks it FATAL only when it exits within
``startsecs`` of its start ``startretries`` times in a row, so a service that runs a few seconds
and dies again (a full disk, a damaged replay file that fails only after the snapshot is read,
a port taken) is restarted without end and nobody is told. :class:`CrashLoops` is the rule: a
service that exits unexpectedly :data:`EXITS` times within :data:`WINDOW_S`, however long each
run lasted, or that supervisord gave up on (FATAL), is in a crash loop until a whole window
passes without an exit. Pure: the caller passes the time.

The watcher (:mod:`services.crashwatch`, a supervisord event listener that ``tfd up`` starts)
feeds it supervisord's events, prints one plain line per crash loop on ``tfd up``'s console
(:func:`crash_loop_line`) and keeps the current ones in the run folder's ``crash-loops.json``
(:func:`write_loops`), which ``tfd status`` reads (:func:`read_loops`): each with the last
error line of the service's log (:func:`last_error_line`).

Example::

    loops = CrashLoops()
    for t in (0.0, 20.0, 40.0):
        began = loops.on_exit(t, "replay")      # True at the third exit: say it once
    loops.current(50.0)                          # {"replay": Loop(exits=3, fatal=False)}
"""

from __future__ import annotations

import collections
import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

EXITS = 3  # unexpected exits within the window that make a crash loop
WINDOW_S = 600.0
TAIL_BYTES = 64 * 1024  # of a service's log, read for its last error line
MAX_LINE = 300
ERROR_LINE = re.compile(r"\b(ERROR|CRITICAL|FATAL)\b|Error\b|Exception\b|^tfd \w+: ")


@dataclass(frozen=True)
class Loop:
    """One service in a crash loop: its exits in the window and whether supervisord gave up."""

    exits: int
    fatal: bool


class CrashLoops:
    """The crash-loop rule (see the module docstring), over every service of a stack."""

    def __init__(self, exits: int = EXITS, window_s: float = WINDOW_S) -> None:
        self.exits, self.window_s = exits, window_s
        self._exits: dict[str, collections.deque[float]] = {}
        self._fatal: set[str] = set()
        self._looping: set[str] = set()

    def _recent(self, now: float, service: str) -> collections.deque[float]:
        times = self._exits.setdefault(service, collections.deque())
        while times and now - times[0] > self.window_s:
            times.popleft()
        return times

    def on_exit(self, now: float, service: str) -> bool:
        """``service`` exited unexpectedly (or before it counted as started); True when this
        exit begins a crash loop (say it now; later exits of the same loop return False)."""
        self._recent(now, service).append(now)
        return self._update(now, service)

    def on_fatal(self, now: float, service: str) -> bool:
        """supervisord gave up on ``service``; True when that begins a crash loop."""
        self._fatal.add(service)
        return self._update(now, service)

    def on_running(self, service: str) -> None:
        """``service`` was started again by hand (after FATAL): no longer given up on."""
        self._fatal.discard(service)

    def _update(self, now: float, service: str) -> bool:
        looping = service in self._fatal or len(self._recent(now, service)) >= self.exits
        began = looping and service not in self._looping
        if looping:
            self._looping.add(service)
        return began

    def current(self, now: float) -> dict[str, Loop]:
        """The services in a crash loop now (a loop ends after a window without an exit)."""
        out: dict[str, Loop] = {}
        for service in sorted(self._looping):
            exits = len(self._recent(now, service))
            if service in self._fatal or exits >= 1:
                out[service] = Loop(exits, service in self._fatal)
            else:
                self._looping.discard(service)
        return out


def last_error_line(log: Path) -> str:
    """The last line of ``log`` that reads as an error (a logged ERROR, an exception's last
    line, a ``tfd <command>:`` refusal), else its last line; ``""`` without a log."""
    try:
        with open(log, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - TAIL_BYTES))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return ""
    lines = [line.strip() for line in lines if line.strip()]
    errors = [line for line in lines if ERROR_LINE.search(line)]
    chosen = errors[-1] if errors else (lines[-1] if lines else "")
    return chosen[:MAX_LINE]


def crash_loop_line(service: str, loop: Loop, last_error: str, window_s: float = WINDOW_S) -> str:
    """The one plain line ``tfd up``'s console prints for a crash loop (and ``tfd status``)."""
    how = (
        "supervisord gave up on it (FATAL)"
        if loop.fatal
        else f"it exited {loop.exits} times in {window_s:.0f} s"
    )
    return f"{service} is in a crash loop: {how}; last error: {last_error or '(its log is empty)'}"


def write_loops(path: Path, loops: dict[str, Loop], logs: Path) -> None:
    """Keep ``loops`` in ``path`` (swapped in whole), each with its log's last error line;
    a full disk leaves the previous file (the console line was printed all the same)."""
    body = {
        name: {**asdict(loop), "last_error": last_error_line(logs / f"{name}.log")}
        for name, loop in loops.items()
    }
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(body, indent=1))
        tmp.replace(path)
    except OSError:
        tmp.unlink(missing_ok=True)


def read_loops(path: Path) -> dict[str, dict[str, Any]]:
    """What :func:`write_loops` kept; empty when there is no (readable) file."""
    try:
        body = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return body if isinstance(body, dict) else {}
