"""``tfd bench e2e --hosts N``: the system across hosts against the same system on one host.

Two layouts of the same run, one after the other in one invocation, TLS and passwords on in both
(``tfd auth init`` for the run, the router's certificate naming its host's address):

- **one host**: router, replay and every actor on this machine, over loopback;
- **N hosts**: Linux network namespaces on one bridge (:mod:`bench.netns`): host ``a`` runs the
  router and the replay, hosts ``b`` .. each run ``--actors-per-host`` actors, and this process
  (the bridge's address, a host of its own) is the learner, all through the router over veth.

In each: the actors' env steps/s (every actor stepping ``--steps`` at once through the replay,
rate limiter off), the learner's updates/s on batches sampled from the replay against resident
tensors (fed/resident, alternating), and a full-size network published as the learner
publishes it (float32, and bfloat16 for actors acting in bf16) until every actor's status
reports it applied. Reported: each figure on N hosts over its figure on one
host (target >= 0.95 for the actors' steps/s and the learner's fed/resident ratio) and the
publish-to-applied milliseconds (target <= 100, moonshot <= 50).

Namespaces give each host its own network stack, not its own CPUs: by default every process
runs on all of this machine's CPUs, so the actors' simulators load the router's host too.
``--split-cpus`` gives the router's host and the learner's side the first half of this process's
CPUs and the actor hosts the rest (each started held to them, :func:`~bench.harness.held_to`),
in both layouts, as separate machines would not share them; each process's CPUs, read back
while it runs, are in the report.

Namespaces need root (``sudo``); without, the bench says why and exits 2. A run's processes and
namespaces are removed at its end, after failures too; their logs stay in a temporary folder,
named at the start.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import zenoh

from bench import harness
from bench.e2e_parts import describe_sizes, learner_seconds, weights_applied, weights_text
from bench.netns import Host, Network
from common import auth
from common.bus import ReplayClient, session_config
from common.config import Config, NetworkConfig
from common.wire import Keys

RUN = "bench-e2e-hosts"
PORT = 7447
WEIGHTS_ID0 = 100  # the idle actors of the weights phase: ids from here


class CpuSplitError(RuntimeError):
    """``--split-cpus`` cannot be honoured here (one CPU)."""


@dataclass(frozen=True)
class CpuSplit:
    """``--split-cpus``: the CPUs of the router's host (router, replay) and of this process
    (the learner's side), and the CPUs of the actor hosts."""

    services: tuple[int, ...]
    actors: tuple[int, ...]

    @classmethod
    def of(cls, cpus: Iterable[int]) -> CpuSplit:
        """The first half of ``cpus`` (at least one) for the services, the rest for the actors.

        Raises:
            CpuSplitError: fewer than two CPUs.
        """
        ordered = sorted(cpus)
        if len(ordered) < 2:
            raise CpuSplitError(f"--split-cpus needs 2 or more CPUs, this process has {ordered}")
        half = len(ordered) // 2
        return cls(tuple(ordered[:half]), tuple(ordered[half:]))

    def argv(self, argv: list[str], actor: bool) -> list[str]:
        """``argv`` started on the actors' CPUs or the services'."""
        return harness.held_to(argv, self.actors if actor else self.services)


@contextlib.contextmanager
def threads_on(cpus: Iterable[int] | None) -> Iterator[None]:
    """Run every thread of this process on ``cpus`` (None: as they are), and torch on as many
    threads as there are of them (two threads on one CPU spin against each other: the
    learner phase's updates/s were 0.82 against 12.6-13.9), until the block ends; then as
    before. Threads started meanwhile take their creator's CPUs."""
    if cpus is None:
        yield
        return

    def every_thread_on(on: set[int]) -> None:
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                os.sched_setaffinity(int(tid), on)

    before, threads = os.sched_getaffinity(0), torch.get_num_threads()
    every_thread_on(set(cpus))
    torch.set_num_threads(len(set(cpus)))
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        every_thread_on(before)


@dataclass
class LayoutFigures:
    layout: str  # "one host", "N hosts"
    actors: int
    actor_steps_per_s: list[float]  # each actor's
    learner_fed_updates_per_s: float
    learner_resident_updates_per_s: float
    weights_ms: list[float]  # publish -> applied by every actor, per trial
    weights_first_ms: float  # the same for the first publication, as the actors start
    weights_arrived_ms: list[float]  # publish -> reached every actor, per trial (the network)
    cpus: dict[str, list[int]]  # each process of the weights phase: the CPUs it may run on

    @property
    def learner_ratio(self) -> float:
        return self.learner_fed_updates_per_s / self.learner_resident_updates_per_s

    @property
    def actors_mean(self) -> float:
        return sum(self.actor_steps_per_s) / max(len(self.actor_steps_per_s), 1)


@dataclass
class HostsBench:
    hosts: int
    actors_per_host: int
    one: LayoutFigures
    many: LayoutFigures
    weights_bytes: dict[str, int]  # the payload by the dtype the actors took
    split: CpuSplit | None  # --split-cpus

    def ratios(self) -> dict[str, float]:
        return {
            "actor_steps_per_s": self.many.actors_mean / self.one.actors_mean,
            "learner_fed_ratio": self.many.learner_ratio / self.one.learner_ratio,
        }

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "hosts": self.hosts,
            "actors_per_host": self.actors_per_host,
            "split_cpus": None if self.split is None else asdict(self.split),
        }
        for name, f in (("one_host", self.one), ("hosts_run", self.many)):
            out[name] = {**asdict(f), "learner_ratio": f.learner_ratio}
        return {**out, "weights_bytes": self.weights_bytes, "ratios": self.ratios()}


def say(msg: str) -> None:
    print(f"bench e2e --hosts: {msg}", file=sys.stderr, flush=True)


class Layout:
    """Where the router, the replay and the actors run (a :class:`Host`, or None: this
    machine), and the processes started there; :meth:`close` stops them."""

    def __init__(
        self, name: str, endpoint: str, router_host: Host | None, actor_hosts: list[Host | None],
        flags: list[str], logs: Path, split: CpuSplit | None,
    ) -> None:  # fmt: skip
        self.name = name
        self.endpoint = endpoint
        self.router_host = router_host
        self.actor_hosts = actor_hosts
        self.flags = flags  # the run's flags, the network's included
        self.logs = logs
        self.split = split
        self.procs: dict[str, subprocess.Popen[bytes]] = {}  # by name, in the order started

    def start(
        self, host: Host | None, name: str, *args: str, actor: bool = False
    ) -> subprocess.Popen[bytes]:
        """``tfd ARGS`` in ``host`` (None: this machine), logged as ``name``; with
        ``--split-cpus`` on the actors' CPUs (``actor``) or the services'."""
        argv = harness.tfd_argv(*args)
        if self.split is not None:
            argv = self.split.argv(argv, actor)
        log = self.logs / f"{self.name.replace(' ', '-')}-{name}.log"
        if host is not None:
            proc = host.popen(argv, log)
        else:
            with open(log, "ab") as out:
                proc = subprocess.Popen(argv, stdout=out, stderr=out, stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def cpus(self) -> dict[str, list[int]]:
        """The CPUs each process still running may run on, by name."""
        seen = {}
        for name, proc in self.procs.items():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    seen[name] = sorted(os.sched_getaffinity(proc.pid))
        return seen

    def log(self, name: str) -> str:
        return (self.logs / f"{self.name.replace(' ', '-')}-{name}.log").read_text()

    def __enter__(self) -> Layout:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        live = [p for p in self.procs.values() if p.poll() is None]
        with contextlib.suppress(subprocess.TimeoutExpired):
            harness.stop(*live, timeout_s=30)
        for p in live:
            if p.poll() is None:
                p.kill()


def _final_counters(text: str) -> dict[str, float]:
    """The JSON line of counters a ``tfd actor --steps`` prints at exit (the last in its log)."""
    for line in reversed(text.splitlines()):
        if line.startswith("{"):
            counters: dict[str, float] = json.loads(line)
            return counters
    raise RuntimeError("an actor exited without its counters (see the logs)")


def run_layout(
    lay: Layout, config: Config, auth_dir: Path, steps: int, updates: int, per_host: int,
    weights_trials: int,
) -> tuple[LayoutFigures, dict[str, int]]:  # fmt: skip
    """Router, replay, then the stepping actors, the learner phase and the weights phase."""
    net = ["--set", f"network.auth_dir={auth_dir}"]
    lay.start(lay.router_host, "router", "router", *lay.flags, *net,
              "--set", f"network.listen={lay.endpoint}")  # fmt: skip
    connect = [*net, "--set", f"network.connect={lay.endpoint}"]
    lay.start(lay.router_host, "replay", "replay", *lay.flags, *connect,
              "--set", "replay.samples_per_insert=-1",
              "--set", "replay.min_size_transitions=1000")  # fmt: skip
    keys = Keys(RUN)

    def session(role: str) -> zenoh.Session:
        conf = NetworkConfig(connect=lay.endpoint, auth_dir=str(auth_dir))
        return zenoh.open(session_config(conf, role))

    with session("learner") as s, session("actor") as filler_s:
        harness.wait_alive(s, keys.alive("replay"))
        ids = [
            (h, k * per_host + j) for k, h in enumerate(lay.actor_hosts) for j in range(per_host)
        ]
        say(f"{lay.name}: {len(ids)} actors stepping {steps} steps each")
        stepping = [
            (i, lay.start(h, f"actor-{i}", "actor", "--id", str(i), "--steps", str(steps),
                          *lay.flags, *connect, actor=True))
            for h, i in ids
        ]  # fmt: skip
        for _, p in stepping:
            p.wait(timeout=900)
        rates = []
        for i, _ in stepping:
            c = _final_counters(lay.log(f"actor-{i}"))
            rates.append(c["env_steps"] / c["stepping_s"])
        say(f"{lay.name}: learner fed by the replay vs resident tensors, {updates} updates each")
        fed_s, bare_s = learner_seconds(
            ReplayClient(s, keys, timeout_s=30), config, updates, ReplayClient(filler_s, keys, 30)
        )
        say(f"{lay.name}: weights publish -> applied by {len(ids)} idle actors")
        idle = [(h, WEIGHTS_ID0 + i) for h, i in ids]
        for h, i in idle:
            lay.start(h, f"actor-{i}", "actor", "--id", str(i), *lay.flags, *connect, actor=True)
        w = weights_applied(s, keys, config, [i for _, i in idle], weights_trials)
        cpus = lay.cpus()
    figures = LayoutFigures(
        lay.name, len(ids), rates, updates / fed_s, updates / bare_s, w.applied_ms, w.first_ms,
        w.arrived_ms, cpus,
    )  # fmt: skip
    return figures, w.sizes


def measure(
    config: Config, config_args: list[str], hosts: int, per_host: int, steps: int, updates: int,
    weights_trials: int, split: CpuSplit | None = None,
) -> HostsBench:  # fmt: skip
    """Both layouts, one after the other; with ``split``, their processes on its CPUs, and this
    one (the learner's side) on the services'."""
    logs = Path(tempfile.mkdtemp(prefix="tfd-bench-e2e-hosts-"))
    say(f"logs in {logs}")
    flags = [*config_args, "--set", f"run.name={RUN}"]
    with threads_on(None if split is None else split.services), Network() as network:
        a = network.host("a")
        remote: list[Host | None] = [network.host(chr(ord("b") + k)) for k in range(hosts - 1)]
        auth_dir = logs / "auth"
        auth.init(auth_dir, [a.address], port=PORT)
        local_port = harness.free_port()
        with Layout(
            "one host", f"tls/127.0.0.1:{local_port}", None, [None] * (hosts - 1),
            [*flags, "--set", "run.root_dir=" + str(logs / "one")], logs, split,
        ) as lay:  # fmt: skip
            one, size = run_layout(lay, config, auth_dir, steps, updates, per_host, weights_trials)
        with Layout(
            f"{hosts} hosts", f"tls/{a.address}:{PORT}", a, remote,
            [*flags, "--set", "run.root_dir=" + str(logs / "many")], logs, split,
        ) as lay:  # fmt: skip
            many, _ = run_layout(lay, config, auth_dir, steps, updates, per_host, weights_trials)
    return HostsBench(hosts, per_host, one, many, size, split)


def format_report(r: HostsBench) -> str:
    lines = [
        f"{r.hosts} hosts: router and replay on host a, {r.actors_per_host} actors on each of "
        f"{r.hosts - 1} more, the learner on the bridge; TLS and passwords on; against the same "
        "run on one host"
    ]
    if r.split is not None:
        lines.append(
            f"--split-cpus: router, replay and the learner's side on CPUs "
            f"{','.join(map(str, r.split.services))}, the actors on "
            f"{','.join(map(str, r.split.actors))}"
        )
    for f in (r.one, r.many):
        each = ", ".join(f"{x:.1f}" for x in f.actor_steps_per_s)
        ms = weights_text(f.weights_ms, f.weights_arrived_ms)
        lines += [
            f"{f.layout}: actors {each} env steps/s (mean {f.actors_mean:.1f}); learner "
            f"{f.learner_fed_updates_per_s:.2f} updates/s fed vs "
            f"{f.learner_resident_updates_per_s:.2f} resident (ratio {f.learner_ratio:.3f}); "
            f"weights ({describe_sizes(r.weights_bytes)}) publish -> applied by {f.actors} actors: "
            f"{ms} (the first, as the actors start: {f.weights_first_ms:.0f} ms)",
        ]
    q = r.ratios()
    lines.append(
        f"{r.hosts} hosts / one host: actor steps/s {q['actor_steps_per_s']:.3f}, learner "
        f"fed/resident {q['learner_fed_ratio']:.3f} (targets >= 0.95); weights publish -> "
        f"applied on {r.hosts} hosts: max {max(r.many.weights_ms):.0f} ms (target <= 100, "
        "moonshot <= 50)"
    )
    return "\n".join(lines)
