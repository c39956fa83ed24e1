"""A tfd run across the hosts of :mod:`bench.netns`, with TLS and passwords on.

:class:`Cluster` writes the run's credentials (``tfd auth init`` naming the router host's
address), starts ``tfd up`` on the router's host (:meth:`Cluster.up`) and ``tfd join`` on the
others (:meth:`Cluster.join`; an actor host gets a folder with only ``actor.json5`` and
``observer.json5``, as docs/operations.md says to copy), each with its own ``run.root_dir``.
Each is a :class:`Supervised`: its supervisord, its programs' pids (``supervisorctl``), its
logs and the actor processes that ran under it (:func:`actor_processes`).

The test process is a host too (the bridge's address): :meth:`Cluster.status` asks the run's
status as ``tfd status`` does, in process; :meth:`Cluster.status_from` runs ``tfd status --json``
inside a host. :func:`stored_chunks` reads which ``(actor, incarnation, seq)`` the replay holds
from its snapshot (the duplicate filter's rows), after a clean stop.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from bench.harness import tfd_argv
from bench.netns import Host
from common import config as cfgmod
from common.bus import ask_status, session_config
from common.wire import ActorStatus, Keys, decode
from services.replay import snapshot
from services.up import status

T = TypeVar("T")
PORT = 7447
# as tests/test_up.py: training starts after a few chunks and weights are published often
SMALL = (
    "replay.min_size_transitions=200", "learner.publish_every_updates=5",
    "learner.batch_size=8", "learner.batches_per_request=2", "actor.chunk_steps=16",
    "viewer.enabled=false",
)  # fmt: skip
ACTOR_FILES = ("actor.json5", "observer.json5")  # what an actor host needs of the folder
STEPPING = re.compile(r"actor (\d+) \(incarnation (0x[0-9a-f]+)\) of run '[^']*' stepping")
STATUS_TIMEOUT_S = 2.0


def wait_for(
    read: Callable[[], T], check: Callable[[T], bool], timeout_s: float, what: str,
    every_s: float = 0.5,
) -> T:  # fmt: skip
    """Poll ``read`` until ``check`` holds; AssertionError naming ``what`` and the last value
    read when ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = read()
        if check(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} (within {timeout_s:g} s); last seen: {value}")
        time.sleep(every_s)


class Expectations:
    """Checks whose failure does not end a test at once: the test goes on measuring (the
    figures of a failed run are the point) and :meth:`verify` fails it at the end with every
    one that did not hold."""

    def __init__(self) -> None:
        self.failed: list[str] = []

    def check(self, ok: bool, what: str) -> bool:
        if not ok:
            self.failed.append(what)
        return ok

    def verify(self) -> None:
        assert not self.failed, "expectations that did not hold:\n- " + "\n- ".join(self.failed)


def sets(items: Sequence[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


@dataclass
class ActorProcess:
    """One actor process, from its program's log: the id it ran as, its incarnation, and its
    final counters (None: it printed none, e.g. it was killed)."""

    program: str
    actor: int
    incarnation: int
    counters: dict[str, Any] | None = None


def actor_processes(program: str, text: str) -> list[ActorProcess]:
    """The actor processes a program's log shows, in order: each ``stepping`` line starts one,
    the JSON line of counters it prints at exit ends it."""
    out: list[ActorProcess] = []
    for line in text.splitlines():
        if match := STEPPING.search(line):
            out.append(ActorProcess(program, int(match.group(1)), int(match.group(2), 16)))
        elif line.startswith("{") and out and out[-1].counters is None:
            try:
                counters = json.loads(line)
            except ValueError:
                continue
            if isinstance(counters, dict) and "chunks_sent" in counters:
                out[-1].counters = counters
    return out


@dataclass
class Supervised:
    """One ``tfd up`` or ``tfd join`` on a host: supervisord in the foreground."""

    host: Host
    root: Path  # its run.root_dir
    run: str
    proc: subprocess.Popen[bytes]
    out: Path  # what the command itself printed
    started: float = field(default_factory=time.monotonic)

    @property
    def run_dir(self) -> Path:
        return self.root / self.run

    @property
    def conf(self) -> Path:
        return self.run_dir / "supervisord.conf"

    def pids(self) -> dict[str, int]:
        """Each RUNNING program's pid, from ``supervisorctl status`` (its socket is a file, so
        this process reaches it across namespaces)."""
        if not self.conf.exists():
            return {}
        shown = subprocess.run(
            [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(self.conf), "status"],
            capture_output=True, text=True, check=False, timeout=30,
        ).stdout  # fmt: skip
        pids: dict[str, int] = {}
        for line in shown.splitlines():
            parts = line.split()
            service = len(parts) >= 4 and parts[0] != "crashwatch"  # the watcher is not one
            if service and parts[1] == "RUNNING" and parts[2] == "pid":
                pids[parts[0].rpartition(":")[2]] = int(parts[3].rstrip(","))  # actors:actor-0
        return pids

    def wait_running(self, programs: int, timeout_s: float = 120) -> dict[str, int]:
        """Until ``programs`` programs run; their pids."""

        def read() -> dict[str, int]:
            assert self.proc.poll() is None, f"{self.host.name}: exited\n{self.said()}"
            return self.pids()

        return wait_for(
            read, lambda p: len(p) >= programs, timeout_s,
            f"{programs} programs running on host {self.host.name}",
        )  # fmt: skip

    def said(self) -> str:
        return self.out.read_text(errors="replace") if self.out.exists() else ""

    def log(self, program: str) -> str:
        path = self.run_dir / "logs" / f"{program}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def actor_log(self, actor: int) -> str:
        """The log of the program that runs actor id ``actor`` here."""
        return self.log(next(p.program for p in self.actors() if p.actor == actor))

    def programs(self) -> list[str]:
        logs = self.run_dir / "logs"
        return sorted(p.stem for p in logs.glob("*.log")) if logs.is_dir() else []

    def actors(self) -> list[ActorProcess]:
        """Every actor process that ran under this supervisord."""
        return [
            a for prog in self.programs() if prog.startswith("actor")
            for a in actor_processes(prog, self.log(prog))
        ]  # fmt: skip

    def stop(self, timeout_s: float = 120) -> int:
        """SIGTERM to supervisord (every service stops cleanly); its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout_s)

    def stopped(self, timeout_s: float = 120) -> int:
        """The exit status, once a SIGTERM already sent has stopped it: one SIGTERM only, for a
        second that lands in supervisord's last moments kills it by the signal (status -15)."""
        return self.proc.wait(timeout=timeout_s)

    def dump_stacks(self) -> None:
        """SIGUSR1 to every running service: each writes its threads' stacks to its log."""
        for pid in self.pids().values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGUSR1)

    def tails(self, chars: int = 2500) -> str:
        """The end of each log, for a failure's report: the actors' first (a report may be cut
        short, and what hangs is most often an actor)."""
        parts = [f"=== {self.host.name}: tfd\n{self.said()[-chars:]}"]
        for prog in sorted(self.programs(), key=lambda p: not p.startswith("actor")):
            parts.append(f"--- {self.host.name}: {prog}\n{self.log(prog)[-chars:]}")
        return "\n".join(parts)


class Cluster:
    """One run across hosts; the first host given to :meth:`up` runs the router."""

    def __init__(self, tmp: Path, run: str, router_host: Host, extra: Sequence[str] = ()) -> None:
        self.tmp, self.run, self.router_host = tmp, run, router_host
        self.endpoint = f"tls/{router_host.address}:{PORT}"
        self.auth = tmp / "auth"
        made = subprocess.run(
            tfd_argv("auth", "init", str(self.auth), "--host", router_host.address),
            capture_output=True, text=True, check=False, timeout=120,
        )  # fmt: skip
        assert made.returncode == 0, made.stderr
        self.settings = [*SMALL, *extra]
        self.started: list[Supervised] = []
        self.observer = cfgmod.load(
            "smoke", None,
            [*self.settings, f"run.name={run}", f"network.connect={self.endpoint}",
             f"network.auth_dir={self.auth}", "network.timeout_s=3"],
        )  # fmt: skip

    def host_auth(self, host: Host) -> Path:
        """An actor host's copy of the credentials: the actor's and the observer's files."""
        folder = self.tmp / host.name / "auth"
        if not folder.is_dir():
            folder.mkdir(parents=True, mode=0o700)
            for name in ACTOR_FILES:
                shutil.copy2(self.auth / name, folder / name)  # keeps the mode (0600)
        return folder

    def _start(self, host: Host, argv: list[str], root: Path) -> Supervised:
        root.mkdir(parents=True, exist_ok=True)
        out = root / f"tfd-{len(self.started)}.out"
        started = Supervised(host, root, self.run, host.popen(argv, out), out)
        self.started.append(started)
        return started

    def up(self, host: Host, actors: int = 0, listen: str = "") -> Supervised:
        """``tfd up`` on ``host``: router (on ``listen``, default the host's address), replay,
        learner and ``actors`` actors."""
        root = self.tmp / host.name
        argv = tfd_argv(
            "up", "--preset", "smoke", "--run", self.run, "--actors", str(actors),
            "--connect", listen or self.endpoint,
            *sets([*self.settings, f"run.root_dir={root}", f"network.auth_dir={self.auth}"]),
        )  # fmt: skip
        return self._start(host, argv, root)

    def join(self, host: Host, actors: int, *extra: str) -> Supervised:
        """``tfd join`` on ``host`` with ``actors`` actors (ids claimed), its own root dir and
        credentials; the run's configuration comes from the learner."""
        root = self.tmp / host.name
        argv = tfd_argv(
            "join", "--connect", self.endpoint, "--run", self.run, "--actors", str(actors),
            *sets([f"network.auth_dir={self.host_auth(host)}", f"run.root_dir={root}", *extra]),
        )  # fmt: skip
        return self._start(host, argv, root)

    def status(self) -> dict[str, Any]:
        """The run's status as ``tfd status --json`` has it, asked from this process (the
        bridge's host); an empty one when the router cannot be reached."""
        try:
            return status(self.observer, timeout_s=STATUS_TIMEOUT_S)
        except zenoh.ZError as exc:
            return {"run": self.run, "alive": [], "actors": [], "error": str(exc)}

    def observing(self) -> zenoh.Session:
        """A session of this process (the bridge's host) that stays open, for :meth:`applied`."""
        return zenoh.open(session_config(self.observer.network))

    def applied(
        self, session: zenoh.Session, ids: set[int], version: int, timeout_s: float
    ) -> dict[int, float]:
        """For each actor of ``ids``, when (its wall clock, ``weights_applied_at``) it applied
        the weights it held when first seen at ``version`` or above: the actors asked every
        0.2 s through ``session`` (``status`` opens one per call, and takes seconds), so a
        later publication rarely comes between the catch-up and the reading that sees it.
        AssertionError naming the actors still below ``version`` after ``timeout_s``."""
        key = f"{Keys(self.run).prefix}/status/actor/*"
        out: dict[int, float] = {}
        deadline = time.monotonic() + timeout_s
        while set(out) != ids:
            assert time.monotonic() < deadline, (
                f"actors {sorted(ids - set(out))} never took weights v{version}"
            )
            for reply in ask_status(session, key, 1.0):
                if reply.ok is None:
                    continue
                st = decode(reply.ok.payload.to_bytes(), ActorStatus)
                if st.actor in ids and st.actor not in out and st.weights_version >= version:
                    out[st.actor] = st.weights_applied_at
            time.sleep(0.2)
        return out

    def status_from(self, host: Host) -> dict[str, Any]:
        """``tfd status --json`` run inside ``host`` with that host's credentials."""
        auth = self.auth if host is self.router_host else self.host_auth(host)
        shown = host.run(
            tfd_argv("status", "--run", self.run, "--connect", self.endpoint,
                     "--set", f"network.auth_dir={auth}", "--json"),
            timeout_s=120,
        )  # fmt: skip
        assert shown.returncode == 0, f"tfd status on {host.name}: {shown.stderr}"
        result: dict[str, Any] = json.loads(shown.stdout)
        return result

    def tails(self) -> str:
        """Every host's logs, after each running service wrote its stacks there; the actors'
        hosts first."""
        for s in self.started:
            s.dump_stacks()
        time.sleep(1.0)
        ordered = sorted(self.started, key=lambda s: s.host is self.router_host)
        return "\n".join(s.tails() for s in ordered)

    def close(self) -> None:
        """Stop what still runs: SIGTERM, then SIGKILL of everything in the hosts (the
        network's close does that)."""
        for s in self.started:
            if s.proc.poll() is None:
                s.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 30
        for s in self.started:
            try:
                s.proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                s.proc.kill()
                s.proc.wait()


# ------------------------------------------------------------------ watching and reporting
@contextlib.contextmanager
def reporting(cluster: Cluster) -> Iterator[None]:
    """On a failure, the end of every log of every host goes into the report."""
    try:
        yield
    except BaseException:
        print(cluster.tails())
        raise


def report(name: str, figures: dict[str, Any]) -> None:
    """The measured figures of a scenario, one line (``pytest -s`` or ``-rP`` shows them)."""
    print(f"multihost figures {name}: {json.dumps(figures, sort_keys=True, default=sorted)}")


Series = list[tuple[float, dict[str, Any]]]  # (monotonic time, status)


def watch(cluster: Cluster, seconds: float) -> Series:
    """The run's status, asked every half second for ``seconds``, with the time of each."""
    out: Series = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out.append((time.monotonic(), cluster.status()))
        time.sleep(0.5)
    return out


class Watcher:
    """:func:`watch` on a thread, until :meth:`stop`; :attr:`series` holds what it read."""

    def __init__(self, cluster: Cluster) -> None:
        self.series: Series = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(cluster,), daemon=True)
        self._thread.start()

    def _run(self, cluster: Cluster) -> None:
        while not self._stop.is_set():
            self.series.append((time.monotonic(), cluster.status()))
            self._stop.wait(0.5)

    def stop(self) -> Series:
        self._stop.set()
        self._thread.join(timeout=30)
        return self.series


def blind(series: Series, since: float) -> float:
    """The longest stretch from ``since`` on in which the learner's status could not be read."""
    longest, last_seen = 0.0, since
    for t, s in series:
        if t >= since and "learner" in s:
            longest, last_seen = max(longest, t - last_seen), t
    return max(longest, series[-1][0] - last_seen) if series else 0.0


def longest_stall(series: Series, since: float, until: float) -> float:
    """The longest time in ``[since, until]`` between two readings that saw the learner's
    update count grow (a reading that could not see the learner counts as no growth)."""
    grew_at, last, longest = since, -1, 0.0
    for t, s in series:
        updates = learner(s).get("updates", -1)
        if t < since:
            last = max(last, updates)
            continue
        if t > until:
            break
        if updates > last:
            longest, grew_at, last = max(longest, t - grew_at), t, updates
    return max(longest, min(until, series[-1][0] if series else until) - grew_at)


def trained(s: dict[str, Any], actors: int) -> bool:
    """The replay and the learner answer, learning has begun, and ``actors`` actors have
    delivered experience and applied learned weights."""
    found = s.get("actors", [])
    return bool(
        "replay" in s and learner(s).get("updates", 0) > 0 and len(found) == actors
        and all(a["chunks_sent"] > 0 and a["weights_version"] >= 1 for a in found)
    )  # fmt: skip


# ------------------------------------------------------------------ reading the figures
def actors_by_id(s: dict[str, Any]) -> dict[int, dict[str, Any]]:
    return {int(a["id"]): a for a in s.get("actors", [])}


def learner(s: dict[str, Any]) -> dict[str, Any]:
    got: dict[str, Any] = s.get("learner", {})
    return got


def number(value: Any) -> float:
    """A status figure as a float (None, NaN: NaN)."""
    return float(value) if isinstance(value, int | float) else math.nan


@dataclass(frozen=True)
class Stored:
    """What the replay's snapshot holds of one actor incarnation (its duplicate filter row)."""

    floor: int
    high: int  # one past the highest seq stored
    missing: tuple[int, ...]  # seqs in [floor, high) never stored

    @property
    def contiguous(self) -> bool:
        """Exactly the seqs 0..high-1, each once (the filter stores a seq at most once)."""
        return self.floor == 0 and not self.missing

    @property
    def count(self) -> int:
        return self.high - self.floor - len(self.missing)


@dataclass(frozen=True)
class ReplaySnapshot:
    stored: dict[tuple[int, int], Stored]  # (actor, incarnation): its seqs
    inserted: int  # transitions ever inserted
    size: int
    streams: list[tuple[int, int, int]]  # open streams (actor, incarnation, robot)


def read_snapshot(run_dir: Path) -> ReplaySnapshot:
    """The replay's snapshot of ``run_dir`` (written at its clean stop)."""
    snap = snapshot.read(run_dir / "replay.snap")
    state = snap.store.state()
    stored = {
        (actor, inc): Stored(floor, high, tuple(missing))
        for actor, inc, floor, high, missing in state.seen
    }
    streams = [
        (int(k[0]), int(k[1]), int(k[2]))
        for k in snap.store.open_streams
        if isinstance(k, tuple) and len(k) == 3
    ]
    return ReplaySnapshot(stored, state.inserted, state.size, streams)
