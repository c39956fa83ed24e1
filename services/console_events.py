"""supervisord's log, said on the console in our words: a service that exits or is started
again, the stop (which service is waited for, for how long at most) and what the stop kept.

supervisord writes its own lines to ``runs/<run>/supervisord.log`` only (``silent``): its
start-up notes (it runs as root, its socket has no password: both true and harmless for a
socket file only its owner can open) are no news to a user. The console reads that file and
says what matters. Pure: log lines and log text in, console lines out; the shell
(:mod:`services.foreground`) reads the files.

The lines read (supervisor 4's wording, ``supervisor/process.py``)::

    spawned: 'actor-0' with pid 4242
    success: actor-0 entered RUNNING state, process has stayed up for > than 2 seconds (startsecs)
    exited: actor-0 (terminated by SIGKILL; not expected)
    gave up: actor-0 entered FATAL state, too many start retries too quickly
    waiting for learner, replay to die
    stopped: learner (exit status 0)
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field

from common.run_record import RunPaths

TAIL_LINES = 5  # of a service's log, shown when it exits
_LINE = re.compile(
    r"^\S+ \S+ [A-Z]+ (?:"
    r"spawned: '(?P<spawned>[^']+)' with pid (?P<pid>\d+)"
    r"|success: (?P<running>\S+) entered RUNNING state.*"
    r"|exited: (?P<exited>\S+) \((?P<how>.*?); (?P<expected>not expected|expected)\)"
    r"|gave up: (?P<fatal>\S+) entered FATAL state.*"
    r"|waiting for (?P<waiting>.+) to die"
    r"|stopped: (?P<stopped>\S+) \((?P<stop_how>.*)\))$"
)


def how_text(how: str) -> str:
    """supervisord's ``terminated by SIGKILL`` / ``exit status 1`` in our words."""
    return how.replace("terminated by", "killed by")


OURS = "tfd up: "  # the start of a line a tfd process of the stack writes for the console


@dataclass
class Programs:
    """Each program's state as supervisord's log tells it, and what to say of a change.

    ``log_tail(name)`` gives the last lines of a program's log (the shell's I/O); ``priority``
    orders the stop (supervisord stops the highest first, one priority at a time)."""

    paths: RunPaths
    priority: dict[str, int]
    log_tail: Callable[[str], list[str]]
    stop_wait_s: float
    running: set[str] = field(default_factory=set)
    exited: set[str] = field(default_factory=set)  # exited, to be started again
    fatal: set[str] = field(default_factory=set)
    all_running_said: bool = False
    _head: frozenset[str] = frozenset()  # the programs being stopped now
    _signalled: dict[str, float] = field(default_factory=dict)  # since when each is stopped

    def on_line(self, now: float, line: str) -> list[str]:
        """The console lines for one line of supervisord's log (none for most). A line of
        ours there (the crash-loop watcher's ``tfd up: ...``, written to supervisord's
        stderr) is said as it is."""
        if line.startswith(OURS):
            return [line.rstrip("\n")]
        m = _LINE.match(line.rstrip("\n"))
        handlers = {
            "spawned": self._spawned, "running": self._running, "exited": self._exited,
            "fatal": self._fatal, "waiting": self._waiting, "stopped": self._stopped,
        }  # fmt: skip
        for group, handler in handlers.items():
            if m is not None and m[group]:
                return handler(now, m)
        return []

    def _spawned(self, now: float, m: re.Match[str]) -> list[str]:
        name = m["spawned"]
        return [f"{name} restarted (pid {m['pid']})"] if name in self.exited else []

    def _running(self, now: float, m: re.Match[str]) -> list[str]:
        self.running.add(m["running"])
        self.exited.discard(m["running"])
        if self.all_running_said or not self.running >= set(self.priority):
            return []
        self.all_running_said = True
        n = len(self.priority)
        return [f"all {n} services running" if n > 1 else f"{m['running']} running"]

    def _exited(self, now: float, m: re.Match[str]) -> list[str]:
        name = m["exited"]
        self.running.discard(name)
        self.exited.add(name)
        log = self.paths.logs / f"{name}.log"
        lines = [f"{name} exited ({how_text(m['how'])}); supervisord starts it again"]
        tail = self.log_tail(name)
        if tail:
            lines.append(f"  the last lines of its log, {log}:")
            lines += [f"  | {t}" for t in tail]
        else:
            lines.append(f"  its log: {log}")
        lines.append(f"  the whole log: tfd logs {name} --run {self.paths.dir.name}")
        return lines

    def _fatal(self, now: float, m: re.Match[str]) -> list[str]:
        name = m["fatal"]
        self.exited.discard(name)
        self.fatal.add(name)
        return [
            f"{name} gave up: it exited too soon after each start, and supervisord no "
            f"longer starts it (`tfd logs {name}`: {self.paths.logs / f'{name}.log'})"
        ]

    def _stopped(self, now: float, m: re.Match[str]) -> list[str]:
        name, how = m["stopped"], m["stop_how"]
        self.running.discard(name)
        if name not in self.priority:  # not a service (the crash-loop watcher)
            return []
        return [f"{name} stopped" + ("" if how == "exit status 0" else f" ({how_text(how)})")]

    def _waiting(self, now: float, m: re.Match[str]) -> list[str]:
        """``waiting for learner (at most 60 s more, then killed); then replay, router``, once for
        each programs being stopped: those of the highest priority left (supervisord says
        every 3 s whom it waits for; the console says it when that changes)."""
        names = [n.strip() for n in m["waiting"].split(",") if n.strip() in self.priority]
        if not names:  # only what is not a service (the crash-loop watcher) is left
            return []
        top = max(self.priority.get(n, 0) for n in names)
        head = frozenset(n for n in names if self.priority.get(n, 0) == top)
        if head == self._head:
            return []  # said when these began to be waited for
        self._head = head
        for name in head:  # its SIGTERM went when it was first among those stopped
            self._signalled.setdefault(name, now)
        left = self.stop_wait_s - (now - min(self._signalled[n] for n in head))
        rest = sorted((n for n in names if n not in head), key=lambda n: -self.priority.get(n, 0))
        then = f"; then {', '.join(rest)}" if rest else ""
        return [
            f"stopping: waiting for {', '.join(sorted(head))} (at most {max(0.0, left):.0f} s "
            f"more, then killed){then}"
        ]

    def troubles(self) -> list[str]:
        """``actor-0 restarting``, ``viewer stopped for good``: the programs not running."""
        out = [f"{n} restarting" for n in sorted(self.exited)]
        return out + [f"{n} stopped for good (FATAL)" for n in sorted(self.fatal)]


_SNAPSHOT = re.compile(r"stopped: snapshot of (\d+) transitions")
_CHECKPOINT = re.compile(r"stopped at update (\d+); checkpoint written")
_KEPT = re.compile(r"(\d+) chunks unacknowledged: kept in (\S+)")


def stop_summary(paths: RunPaths, since_stop: dict[str, str]) -> list[str]:
    """What the stop kept, from what each program's log said after the stop began
    (``since_stop[name]``): the replay's snapshot, the learner's checkpoint, each actor's
    chunks delivered (its last counters) and those kept for the next start."""
    lines = ["stopped; kept:"]
    for name, text in sorted(since_stop.items()):
        if name == "replay":
            m = _SNAPSHOT.search(text)
            said = (
                f"snapshot of {int(m[1]):,} transitions, {paths.replay_snapshot}"
                if m
                else f"no snapshot line in its log (it keeps its append log, {paths.replay_log})"
            )
        elif name == "learner":
            m = _CHECKPOINT.search(text)
            said = (
                f"checkpoint at update {int(m[1]):,}, {paths.checkpoint}"
                if m
                else "no checkpoint written at the stop (the last periodic one stays)"
            )
        elif name.startswith("actor"):
            said = _actor_kept(text)
        else:
            continue
        lines.append(f"  {name}: {said}")
    return lines


def _actor_kept(text: str) -> str:
    """``412 chunks delivered`` (and ``3 kept in PATH for the next start``) from an actor's last
    counters line (JSON) and its spool line."""
    delivered = None
    for line in reversed(text.splitlines()):
        if line.startswith("{"):
            try:
                counters = json.loads(line)
            except ValueError:
                continue
            if isinstance(counters, dict) and "chunks_sent" in counters:
                delivered = int(counters["chunks_sent"])
                break
    said = f"{delivered:,} chunks delivered" if delivered is not None else "no final counters"
    if m := _KEPT.search(text):
        said += f", {int(m[1])} kept in {m[2]} for the next start"
    return said
