"""What ``tfd up`` and ``tfd join`` show on their console while the run goes: the progress
line, and the screen that holds it. Pure: figures in, text out (no sockets, threads or clocks;
the time is an argument), so every line is tested by value.

:class:`Progress` turns successive ``tfd status`` readings into the progress line::

    p = Progress()
    p.lines(12.0, status, window, troubles=[])
    # ['0:12 env 480 steps (40.0/s, 2 actors) | replay 400 (35.0/s in) | learner 60 updates
    #   (5.0/s) | weights v12, policy lag p95 1.0 versions, 2.1 s | episodes 3, 1 success in
    #   the last 3']

Rates are taken over the interval since the previous reading (the first reading uses each
service's own rate), so they say how the run goes now. Env steps count on across an actor's
restart: a restarted actor's count starts again at 0, and the line adds its new steps to its
predecessor's instead of going back.

:class:`Screen` prints on a terminal by redrawing the progress block in place (carriage return,
cursor up, clear to the end of the screen) and printing events above it; on anything else
(a pipe, a file) it prints plain lines: each progress block once, each event once, no escape
sequences.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TextIO

WINDOW = 100  # the paper's "number of successes": among the last 100 training episodes


@dataclass
class EpisodeWindow:
    """The last :data:`WINDOW` finished episodes' successes, in the order they ended."""

    successes: deque[bool] = field(default_factory=lambda: deque(maxlen=WINDOW))
    seen: int = 0  # episodes ended since the window began

    def add(self, success: bool) -> None:
        self.successes.append(success)
        self.seen += 1

    def text(self) -> str:
        n = len(self.successes)
        if n == 0:
            return "no episode ended yet"
        won = sum(self.successes)
        return f"{won} success{'' if won == 1 else 'es'} in the last {n}"


def lag_text(figures: dict[str, Any], versions_key: str, seconds_key: str) -> str:
    """A p95 policy lag, in versions and seconds, as `tfd status` and the progress line say."""
    versions = float(figures.get(versions_key, math.nan))
    seconds = float(figures.get(seconds_key, math.nan))
    if not math.isfinite(versions):
        return "policy lag not measured yet"
    timed = f", {seconds:.1f} s" if math.isfinite(seconds) else ""
    return f"policy lag p95 {versions:.1f} versions{timed}"


def policy_lag(learner: dict[str, Any]) -> str:
    """The learner's: the age of the rows it trains on."""
    return lag_text(learner, "lag_versions_p95", "lag_s_p95")


def count(n: float) -> str:
    """``12,345``: a whole number with thousands separators."""
    return f"{int(n):,}"


def elapsed(seconds: float) -> str:
    """``1:02:03`` or ``2:03``: time since the start."""
    s = max(0, int(seconds))
    h, m = divmod(s // 60, 60)
    return f"{h}:{m:02d}:{s % 60:02d}" if h else f"{m}:{s % 60:02d}"


@dataclass
class Progress:
    """Successive status readings (``services.up.status``'s dicts) to progress lines."""

    _at: float | None = None
    _actor_steps: dict[int, int] = field(default_factory=dict)  # each actor's last count
    _env_steps: int = 0  # every shown actor's steps since this console began, restarts summed
    _inserted: int | None = None
    _updates: int | None = None

    def lines(
        self, now: float, status: dict[str, Any], window: EpisodeWindow, troubles: list[str]
    ) -> list[str]:
        """The progress block at ``now`` (seconds since the start): one line of figures, and
        one naming each service that is down, restarting or not answering."""
        dt = now - self._at if self._at is not None else math.nan
        parts = [f"{elapsed(now)} {self._actors(status['actors'], dt)}"]
        if "replay" in status:
            parts.append(self._replay(status["replay"], dt))
        if "learner" in status:
            parts.append(self._learner(status["learner"], dt))
        episodes = status.get("learner", {}).get("episodes")
        if episodes is None:  # actors only (tfd join): this host's actors' own episodes
            episodes = sum(a.get("episodes", 0) for a in status["actors"])
        episodes = max(episodes, window.seen)  # the learner records an episode a bit later
        parts.append(f"episodes {count(episodes)}, {window.text()}")
        self._at = now
        out = [" | ".join(parts)]
        if troubles:
            out.append(f"  not well: {'; '.join(troubles)}")
        return out

    def _actors(self, actors: list[dict[str, Any]], dt: float) -> str:
        new = 0
        for a in actors:
            before = self._actor_steps.get(a["id"])
            steps = int(a["env_steps"])
            # a count below the last one is a restarted actor's: all of it is new
            new += steps if before is None or steps < before else steps - before
            self._actor_steps[a["id"]] = steps
        first = math.isnan(dt)
        rate = sum(float(a["steps_per_s"]) for a in actors) if first else new / max(dt, 1e-9)
        self._env_steps += new
        n = len(actors)
        return f"env {count(self._env_steps)} steps ({rate:.1f}/s, {n} actor{'s' * (n != 1)})"

    def _replay(self, replay: dict[str, Any], dt: float) -> str:
        inserted = int(replay["inserted"])
        rate = _rate(inserted, self._inserted, dt, float(replay["insert_per_s"]))
        self._inserted = inserted
        return f"replay {count(replay['size'])} ({rate:.1f}/s in)"

    def _learner(self, learner: dict[str, Any], dt: float) -> str:
        updates = int(learner["updates"])
        rate = _rate(updates, self._updates, dt, float(learner["updates_per_s"]))
        self._updates = updates
        weights = f"weights v{learner['weights_version']}, {policy_lag(learner)}"
        return f"learner {count(updates)} updates ({rate:.1f}/s) | {weights}"


def _rate(total: int, before: int | None, dt: float, own: float) -> float:
    """Per second over the interval; the service's own rate on the first reading, or where the
    count went back (a restarted service)."""
    if before is None or math.isnan(dt) or total < before:
        return own
    return (total - before) / max(dt, 1e-9)


class Screen:
    """The console's output: the progress block redrawn in place on a terminal, plain lines
    elsewhere. Events print above the block and stay; the block is what changes."""

    def __init__(self, out: TextIO, tty: bool, width: int = 0) -> None:
        self.out = out
        self.tty = tty
        self.width = width  # a terminal's columns: a longer line is cut (it would wrap)
        self._block: list[str] = []  # drawn last, on a terminal

    def _fit(self, line: str) -> str:
        if self.width and len(line) >= self.width:
            return line[: self.width - 2] + "…"
        return line

    def _erase(self) -> str:
        """On a terminal: back to the first line of the block, and clear it to the end."""
        if not self._block:
            return ""
        up = len(self._block) - 1
        return "\r" + (f"\x1b[{up}A" if up else "") + "\x1b[J"

    def _draw(self) -> str:
        return "\n".join(self._fit(line) for line in self._block)

    def progress(self, lines: list[str]) -> None:
        """Show the progress block: redrawn on a terminal, printed once elsewhere."""
        if self.tty:
            text = self._erase()
            self._block = list(lines)
            self._write(text + self._draw())
        else:
            self._write("".join(f"{line}\n" for line in lines))

    def event(self, lines: list[str]) -> None:
        """Print lines that stay (an exit, a restart, the stop): above the block on a
        terminal."""
        if self.tty:
            text = self._erase() + "".join(f"{line}\n" for line in lines)
            self._write(text + self._draw())
        else:
            self._write("".join(f"{line}\n" for line in lines))

    def close(self) -> None:
        """Leave the last block on the screen, ending its line."""
        if self.tty and self._block:
            self._write("\n")
            self._block = []

    def _write(self, text: str) -> None:
        self.out.write(text)
        self.out.flush()
