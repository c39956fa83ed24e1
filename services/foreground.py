"""``tfd up`` and ``tfd join`` in the foreground: supervisord as a child, the console around it.

The thin shell of :mod:`services.console` and :mod:`services.console_events`: it starts
supervisord (its own session, so a terminal's Ctrl-C reaches only this process, which then
stops the stack in order; it dies with this process, should this one be killed), follows
supervisord's log file, asks the run's status every ``run.progress_s`` on a thread of its own
(one Zenoh session, kept) and listens to the actors' finished episodes. Only the main thread
writes to the console; the status thread and Zenoh's callback hand it what they read through
a queue.
"""

from __future__ import annotations

import ctypes
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from common.bus import session_config
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import EpisodeEnd, Keys, WireError, decode
from services.console import EpisodeWindow, Progress, Screen
from services.console_events import TAIL_LINES, Programs, stop_summary
from services.heard import Hearing
from services.logs import LogFollower

TICK_S = 0.25  # how often the console reads supervisord's log
PR_SET_PDEATHSIG = 1


@dataclass
class Console:
    """What one ``tfd up`` shows: where the run is, how often, and which actors are its own."""

    paths: RunPaths
    network: NetworkConfig  # how this host's services reach the router
    run: str
    programs: dict[str, int]  # name: supervisord priority
    stop_wait_s: float
    progress_s: float
    # services.up.read_status, given (this module is below the command's): (session, keys) ->
    # the status dict of ``tfd status --json``
    read_status: Callable[[zenoh.Session, Keys], dict[str, Any]]
    quiet: bool = False
    own_actors: Callable[[], set[int] | None] = lambda: None  # None: every actor of the run
    header: list[str] = field(default_factory=list)


def tail(path: Path, n: int = TAIL_LINES, span: int = 16384) -> list[str]:
    """The last ``n`` lines of a file (of its last ``span`` bytes)."""
    if not path.exists():
        return []
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - span))
        text = f.read().decode(errors="replace")
    return [line for line in text.splitlines() if line.strip()][-n:]


def _die_with_parent() -> None:
    """In supervisord's child, before exec: SIGTERM to it when ``tfd up`` dies (Linux)."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def seed_window(paths: RunPaths, window: EpisodeWindow) -> None:
    """The run record's last episodes, where this host holds it (a resumed run's window)."""
    for line in tail(paths.episodes, window.successes.maxlen or 100, span=1 << 20):
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("success"), bool):
            window.add(row["success"])


def poll_status(console: Console, inbox: queue.Queue[Any], halt: threading.Event) -> None:
    """Every ``progress_s``: the run's status into ``inbox``; each finished episode too.
    Reopens its session when the router cannot be reached (it may be starting)."""
    keys = Keys(console.run)
    conf = session_config(console.network)

    def on_episode(sample: zenoh.Sample) -> None:  # on Zenoh's thread: decode and hand over
        try:
            inbox.put(("episode", decode(sample.payload.to_bytes(), EpisodeEnd)))
        except WireError:
            inbox.put(("refused", str(sample.key_expr)))

    while not halt.is_set():
        try:
            session = zenoh.open(conf)
        except zenoh.ZError:
            halt.wait(1.0)
            continue
        with session:
            sub = session.declare_subscriber(keys.telemetry_episodes, on_episode)
            next_at = time.monotonic()
            while not halt.wait(max(0.0, next_at - time.monotonic())):
                next_at = max(next_at + console.progress_s, time.monotonic())
                try:
                    inbox.put(("status", time.monotonic(), console.read_status(session, keys)))
                except zenoh.ZError:  # the router went (it stops last): a new session
                    break
            del sub  # undeclared with the session


class Shell:
    """The main thread's state: what is on the screen and what it is made from."""

    def __init__(self, console: Console, screen: Screen, started: float) -> None:
        self.console, self.screen, self.started = console, screen, started
        lease = json.loads(session_config(console.network).get_json("transport/link/tx/lease"))
        self.hearing = Hearing(lease_s=float(lease) / 1000)
        self.progress = Progress()
        self.window = EpisodeWindow()
        self.refused = 0  # episode messages that failed validation
        self.programs = Programs(
            console.paths, console.programs,
            lambda name: tail(console.paths.logs / f"{name}.log"), console.stop_wait_s,
        )  # fmt: skip

    def on_item(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        own = self.console.own_actors()
        if kind == "episode":
            if own is None or item[1].actor in own:
                self.window.add(item[1].success)
        elif kind == "refused":
            self.refused += 1
        elif kind == "status" and not self.console.quiet:
            now, s = item[1], dict(item[2])
            if own is not None:
                s["actors"] = [a for a in s["actors"] if a["id"] in own]
            ours = {n for n in [*s["alive"], *s["heard_s"]] if _ours(n, own)}
            heard = {n: v for n, v in s["heard_s"].items() if n in ours}
            self.hearing.on_status(now, ours & set(s["alive"]), set(heard), heard)
            troubles = self.programs.troubles() + self.hearing.troubles(now)
            troubles += crash_loops(s)
            if self.refused:
                troubles.append(f"{self.refused} malformed episode messages refused")
            self.screen.width = columns()
            self.screen.progress(self.progress.lines(now - self.started, s, self.window, troubles))


def columns() -> int:
    """The terminal's width (0: not a terminal, nothing is cut)."""
    try:
        return os.get_terminal_size(sys.stdout.fileno()).columns
    except OSError:
        return 0


def _ours(name: str, own: set[int] | None) -> bool:
    """Whether a status name (``actor/3``, ``learner/0``) is shown: every service, or of the
    actors only this host's."""
    service, _, ident = name.partition("/")
    return own is None or service != "actor" or (ident.isdigit() and int(ident) in own)


def crash_loops(s: dict[str, Any]) -> list[str]:
    """Issue 37's spot: a service's status may carry ``crash_loop`` (its last error line)."""
    named: list[tuple[str, Any]] = [(n, s[n]) for n in ("replay", "learner", "viewer") if n in s]
    named += [(f"actor/{a['id']}", a) for a in s["actors"]]
    return [f"{n} crash-looping: {f['crash_loop']}" for n, f in named if f.get("crash_loop")]


def start_supervisord(conf: Path, log: Path) -> subprocess.Popen[bytes]:
    """supervisord in the foreground of a session of its own, its output appended to ``log``;
    it gets SIGTERM should this process die."""
    with open(log, "ab") as sink:  # no thread of ours runs yet (preexec_fn)
        return subprocess.Popen(
            [sys.executable, "-m", "supervisor.supervisord", "-n", "-c", str(conf)],
            stdin=subprocess.DEVNULL, stdout=sink, stderr=sink, start_new_session=True,
            preexec_fn=_die_with_parent,  # noqa: PLW1509
        )  # fmt: skip


def begin_stop(console: Console, screen: Screen) -> dict[str, LogFollower]:
    """Say the stop; each program's log from here on (what the stop summary reads)."""
    screen.close()
    screen.event([
        f"stopping: SIGTERM to every service, each given up to {console.stop_wait_s:.0f} s "
        "(actors deliver what they hold, the learner writes its checkpoint, the replay its "
        "snapshot)"
    ])  # fmt: skip
    return {n: LogFollower(console.paths.logs / f"{n}.log") for n in console.programs}


def run(console: Console, conf: Path) -> int:
    """Run supervisord with ``conf`` until it exits; stop it on Ctrl-C or SIGTERM, saying what
    the stop waits for and, at the end, what it kept. Returns supervisord's exit status."""
    paths = console.paths
    supervisor_log = LogFollower(paths.supervisord_log)
    proc = start_supervisord(conf, supervisor_log.path)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    screen = Screen(sys.stdout, sys.stdout.isatty())
    shell = Shell(console, screen, time.monotonic())
    if paths.episodes.exists() and console.own_actors() is None:
        seed_window(paths, shell.window)
    screen.event(console.header)
    inbox: queue.Queue[Any] = queue.Queue()
    halt = threading.Event()
    poller = threading.Thread(target=poll_status, args=(console, inbox, halt), daemon=True)
    if not console.quiet:  # the status and the episodes are for the progress line only
        poller.start()
    since_stop: dict[str, LogFollower] | None = None
    while proc.poll() is None:
        for line in supervisor_log.lines():
            screen.event(shell.programs.on_line(time.monotonic(), line))
        while not inbox.empty():
            item = inbox.get_nowait()
            if since_stop is None:  # no progress line below the stop's lines
                shell.on_item(item)
        if stop.is_set() and since_stop is None:
            halt.set()
            since_stop = begin_stop(console, screen)
            proc.send_signal(signal.SIGTERM)
        time.sleep(TICK_S)
    for line in supervisor_log.lines():
        screen.event(shell.programs.on_line(time.monotonic(), line))
    halt.set()
    screen.close()
    if since_stop is not None:
        screen.event(stop_summary(paths, {n: "\n".join(f.lines()) for n, f in since_stop.items()}))
    else:
        screen.event([
            f"supervisord exited by itself (status {proc.returncode}); the last lines of "
            f"{supervisor_log.path}:", *(f"  | {t}" for t in tail(supervisor_log.path)),
        ])  # fmt: skip
    if poller.is_alive():
        poller.join(timeout=5)
    return proc.returncode if since_stop is not None else (proc.returncode or 1)
