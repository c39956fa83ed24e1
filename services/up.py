"""``tfd up``, ``tfd router`` and ``tfd status``: the whole system under supervisord.

``tfd up`` resolves the configuration once into ``runs/<run>/config.toml``, writes
``runs/<run>/supervisord.conf`` with one program per service (router, replay, learner, N actors,
viewer, each ``tfd <service> --config runs/<run>/config.toml`` plus its network flags) and runs
supervisord as its child, with the console around it (:mod:`services.foreground`: the progress
line, exits and restarts, the stop): Ctrl-C or SIGTERM stops every service with SIGTERM (the
replay writes its snapshot, the learner its checkpoint), and a service that dies is
restarted. ``--role actors --connect tcp/HOST:7447`` runs only actors, for a second machine.

Before anything is written, :func:`services.upguard.check_start` refuses a second set of the
run's services. The actors form one supervisord group, so a stop signals them all at once
(supervisord stops one group at a time, waiting for each). A crash-loop watcher
(:mod:`services.crashwatch`) runs beside the services and names a service that keeps exiting
on the console and in ``tfd status``."""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from common import bus
from common.bus import session_config
from common.cliargs import stacks_on_sigusr1
from common.config import Config, NetworkConfig
from common.run_record import RunPaths, write_config
from common.wire import ActorStatus, Keys, Status, WireError, decode_status
from services import crashloop, upguard
from services.console import lag_text, policy_lag
from services.crashwatch import EVENTS

STOP_WAIT_S = 60
# Where the router listens unless network.listen says otherwise: where every service looks for it.
ROUTER_ENDPOINT = bus.ROUTER_ENDPOINT
WILDCARDS = ("0.0.0.0", "[::]")

PROGRAM = """
[program:{name}]
command={command}
priority={priority}
autostart=true
autorestart=true
startsecs=2
startretries=10
stopsignal=TERM
stopwaitsecs={stop_wait}
stopasgroup=true
killasgroup=true
redirect_stderr=true
stdout_logfile={log}
stdout_logfile_maxbytes=50MB
stdout_logfile_backups=3
"""

HEADER = """; written by `tfd up`; edit the run's config.toml instead and start again
[supervisord]
nodaemon=true
silent=true
logfile={dir}/supervisord.log
pidfile={dir}/supervisord.pid
childlogdir={dir}/logs

[unix_http_server]
file={dir}/supervisor.sock

[rpcinterface:supervisor]
supervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface

[supervisorctl]
serverurl=unix://{dir}/supervisor.sock
"""

# the crash-loop watcher: its stderr is supervisord's own, the console of `tfd up`
WATCHER = """
[eventlistener:crashwatch]
command={command}
events={events}
priority=1
autorestart=true
stdout_logfile=NONE
stderr_logfile=/dev/fd/2
stderr_logfile_maxbytes=0
"""

# one group for every actor: a stop signals them together (one group at a time otherwise)
ACTORS_GROUP = """
[group:actors]
programs={programs}
priority=40
"""


@dataclass(frozen=True)
class Service:
    name: str
    args: list[str]
    priority: int


@dataclass(frozen=True)
class HostServices:
    """What ``tfd up`` or ``tfd join`` runs on this host: ``role`` ``all`` (the router, the
    replay, the learner, the viewer if asked, and ``actors`` actors) or ``actors`` (only they);
    the actors' ids count from ``first_actor``, or with ``auto_ids`` (``tfd join``) each claims a
    free one; ``router``: the router's endpoint (empty: network.connect); ``start_empty``: the
    replay sets damaged files aside (``tfd replay --start-empty``)."""

    role: str
    actors: int
    first_actor: int
    router: str
    auto_ids: bool = False
    start_empty: bool = False


def services(host: HostServices, viewer: bool = True) -> list[Service]:
    """What runs on this host: everything (``all``, with the viewer if asked) or only actors."""
    # empty (--role actors without --connect): network.connect, else the auth file's endpoint
    router = host.router
    connect = ["--set", f"network.connect={local_endpoint(router)}"] if router else []
    out: list[Service] = []
    if host.role == "all":
        listen = ["--set", f"network.listen={router}"] if router else []
        out.append(Service("router", ["router", *listen], 10))
        empty = ["--start-empty"] if host.start_empty else []
        out.append(Service("replay", ["replay", *connect, *empty], 20))
        out.append(Service("learner", ["learner", *connect], 30))
        if viewer:
            out.append(Service("viewer", ["viewer", *connect], 50))
    for k in range(host.actors):
        if host.auto_ids:  # tfd join: each claims a free id, the one of its slot when it can
            out.append(
                Service(f"actor-{k}", ["actor", "--id", "auto", "--slot", str(k), *connect], 40)
            )
            continue
        ident = host.first_actor + k
        out.append(Service(f"actor-{ident}", ["actor", "--id", str(ident), *connect], 40))
    return out


def local_endpoint(endpoint: str) -> str:
    """How a service on the router's host reaches a router listening on ``endpoint``: a
    wildcard address (every interface) is reached on 127.0.0.1."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    return f"{proto}/127.0.0.1:{port}" if host in WILDCARDS else endpoint


def write_supervisor_config(config: Config, host: HostServices) -> Path:
    """Write ``config.toml`` and ``supervisord.conf`` into the run folder; returns the latter."""
    paths = RunPaths(RunPaths.of(config.run).dir.resolve())
    paths.logs.mkdir(parents=True, exist_ok=True)
    config_file = write_config(paths, config)
    parts = [HEADER.format(dir=paths.dir)]
    watcher = [sys.executable, "-m", "services.crashwatch", str(paths.dir)]
    parts.append(WATCHER.format(command=shlex.join(watcher), events=EVENTS))
    listed = services(host, config.viewer.enabled)
    actor_names = [svc.name for svc in listed if svc.args[0] == "actor"]
    if actor_names:
        parts.append(ACTORS_GROUP.format(programs=",".join(actor_names)))
    for svc in listed:
        argv = [sys.executable, "-m", "services.cli", *svc.args, "--config", str(config_file)]
        parts.append(
            PROGRAM.format(
                name=svc.name,
                command=shlex.join(argv),
                priority=svc.priority,
                stop_wait=STOP_WAIT_S,
                log=paths.logs / f"{svc.name}.log",
            )
        )
    paths.supervisord_conf.write_text("".join(parts))
    return paths.supervisord_conf


def up(config: Config, host: HostServices, quiet: bool = False) -> int:
    """Run supervisord with the run's services in the foreground, the console around it
    (:mod:`services.foreground`), until Ctrl-C or SIGTERM; returns its exit status, or 1 (said
    on stderr, nothing written) when the run's services are up already or the router's port
    is taken (:func:`services.upguard.check_start`).

    Raises:
        ConfigError: the router's endpoint is refused (beyond loopback without TLS and
            authentication): said now, not in a log after supervisord's restarts.
    """
    from services import foreground

    router = host.router
    if host.role == "all":
        session_config(dataclasses.replace(config.network, listen=router), "router")
    endpoint = router or ROUTER_ENDPOINT
    try:
        upguard.check_start(config, host.role, endpoint, local_endpoint(endpoint))
    except upguard.StartRefusedError as exc:
        print(f"tfd: {exc}", file=sys.stderr, flush=True)
        return 1
    if (warning := upguard.free_space_warning(config)) is not None:
        print(f"tfd up: warning: {warning}", file=sys.stderr, flush=True)
    path = write_supervisor_config(config, host)
    programs = services(host, config.viewer.enabled)
    paths = RunPaths(path.parent)
    who, n = "tfd join" if host.auto_ids else "tfd up", len(programs)
    header = [
        f"{who}: {n} service{'s' * (n != 1)} of run {config.run.name!r} "
        f"({', '.join(p.name for p in programs)}); logs in {paths.logs} (`tfd logs`); "
        f"Ctrl-C stops {'them all' if n != 1 else 'it'}"
    ]
    if host.role == "all" and config.viewer.enabled:
        header.append(f"{who}: live view at {config.viewer.url}")
    network = config.network
    if router:
        network = dataclasses.replace(network, connect=local_endpoint(router), listen="")
    console = foreground.Console(
        paths, network, config.run.name, {p.name: p.priority for p in programs},
        STOP_WAIT_S, config.run.progress_s, read_status, quiet,
        own_actors(paths, host), header,
    )  # fmt: skip
    return foreground.run(console, path)


def own_actors(paths: RunPaths, host: HostServices) -> Callable[[], set[int] | None]:
    """The ids of this host's actors, as the console asks for them: every actor of the run
    (``None``) with ``--role all``; else the fixed ids, or those the actors claimed (each
    writes its slot's ``actor-slot-K.id``)."""
    if host.role == "all":
        return lambda: None
    if not host.auto_ids:
        return lambda: set(range(host.first_actor, host.first_actor + host.actors))

    def claimed() -> set[int]:
        files = (paths.dir / f"actor-slot-{k}.id" for k in range(host.actors))
        return {int(t) for f in files if f.is_file() and (t := f.read_text().strip()).isdigit()}

    return claimed


def router(net: NetworkConfig) -> int:
    """``tfd router``: a Zenoh session in router mode until SIGTERM or Ctrl-C."""
    conf = session_config(net, "router")
    endpoint = ", ".join(json.loads(conf.get_json("listen/endpoints")))
    stop = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    stacks_on_sigusr1()
    with zenoh.open(conf):
        print(f"tfd router: listening on {endpoint}", file=sys.stderr, flush=True)
        while not stop:
            time.sleep(0.2)
    return 0


def status(config: Config, timeout_s: float = 3.0) -> dict[str, Any]:
    """Who is alive in the run and each service's figures (:func:`read_status`), asked through
    a session of its own."""
    with zenoh.open(session_config(config.network)) as session:
        out = read_status(session, Keys(config.run.name), timeout_s)
    # kept by the run's crash-loop watcher (tfd up on this host): service -> exits, fatal,
    # last_error
    out["crash_loops"] = crashloop.read_loops(RunPaths.of(config.run).crash_loops)
    return out


def read_status(session: zenoh.Session, keys: Keys, timeout_s: float = 3.0) -> dict[str, Any]:
    """Who is alive in the run and each service's figures; ``silent``: the alive services that
    sent no status in time, ``unreadable``: status replies that failed validation (key: why),
    ``heard_s``: per service that answered, the seconds from its reply to the end of the ask."""
    out: dict[str, Any] = {"run": keys.run, "alive": [], "actors": []}
    answered: dict[str, float] = {}  # name: when its reply came (monotonic)
    unreadable: list[str] = []
    alive: set[str] = set()

    def read_alive() -> None:
        for reply in session.liveliness().get(keys.every_alive, timeout=1.0):
            if reply.ok is not None:
                alive.add(keys.named(str(reply.ok.key_expr)))

    deadline = time.monotonic() + timeout_s  # the session connects in the background
    while not alive and time.monotonic() < deadline:
        read_alive()
        if not alive:
            time.sleep(0.2)
    for reply in bus.ask_status(session, keys.every_status, timeout_s):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        answered[keys.named(key)] = time.monotonic()
        try:
            msg = decode_status(reply.ok.payload.to_bytes())
        except WireError as exc:
            unreadable.append(f"{key}: {exc}")
            continue
        if isinstance(msg, ActorStatus):
            out["actors"].append(figures(msg))
        else:
            out[msg.service] = figures(msg)
    read_alive()  # again, now that the session has seen every token
    out["alive"] = sorted(alive)
    out["silent"] = sorted(alive - set(answered))
    out["unreadable"] = unreadable
    out["actors"].sort(key=lambda a: a.get("id", 0))
    end = time.monotonic()
    out["heard_s"] = {name: round(end - at, 1) for name, at in sorted(answered.items())}
    return out


def figures(msg: Status) -> dict[str, Any]:
    """A service's status as ``tfd status`` shows it: whole numbers as integers, an actor's id
    as ``id``; the replay's rejection counts are left out."""
    fields = asdict(msg)
    fields.pop("refused_by_reason", None)
    named = {"id" if k == "actor" else k: v for k, v in fields.items()}
    return {
        k: int(v) if isinstance(v, int | float) and float(v).is_integer() else v
        for k, v in named.items()
    }


def hosts(s: dict[str, Any]) -> dict[str, list[str]]:
    """``host (address)``: the services that answered from it."""
    out: dict[str, list[str]] = {}
    named: list[tuple[str, Any]] = [(n, s[n]) for n in SINGLES if n in s]
    named += [(f"actor/{a['id']}", a) for a in s["actors"]]
    for name, figs in named:
        where = f"{figs.get('host') or '?'} ({figs.get('address') or '?'})"
        out.setdefault(where, []).append(name)
    return out


def heard_texts(s: dict[str, Any]) -> dict[str, str]:
    """Each service's ``heard 0.4 s ago`` (``replay/0``: text): a watch's own (``heard``,
    :class:`services.heard.Hearing`), else this ask's replies (``heard_s``)."""
    if "heard" in s:
        return dict(s["heard"])
    return {name: f"heard {ago:.1f} s ago" for name, ago in s.get("heard_s", {}).items()}


def replay_row(r: dict[str, Any]) -> str:
    return (
        f"replay: size {r['size']}, inserted {r['inserted']}, sampled {r['sampled']}; "
        f"arriving experience {lag_text(r, 'insert_lag_versions_p95', 'insert_lag_s_p95')}"
    )


def learner_row(ln: dict[str, Any]) -> str:
    return (
        f"learner: updates {ln['updates']}, weights v{ln['weights_version']}, {policy_lag(ln)}"
        f"{reopened(ln)}"
    )


def viewer_row(v: dict[str, Any]) -> str:
    return f"viewer: {v['drawn']} messages drawn, {v['dropped']} dropped"


def actor_row(a: dict[str, Any]) -> str:
    return (
        f"actor {a['id']}: {a['env_steps']} env steps ({a['steps_per_s']:.1f}/s), "
        f"{a['episodes']} episodes, weights v{a['weights_version']}; sender {a['state']}, "
        f"{a['buffered']} buffered, last delivered {delivered(a)}, "
        f"waited {a['throttled_s']:.0f} s on the limiter and "
        f"{a['outage_s']:.0f} s on outages, {a['dropped']} dropped; replay answered "
        f"{a['duplicates']} duplicates, refused {a['refused']} and {a['stale']} stale"
        f"{reopened(a)}"
    )


# the services a run has one of (``replay/0``), in the order ``tfd status`` shows them
SINGLE_ROWS: tuple[tuple[str, Callable[[dict[str, Any]], str]], ...] = (
    ("replay", replay_row),
    ("learner", learner_row),
    ("viewer", viewer_row),
)
SINGLES = tuple(name for name, _ in SINGLE_ROWS)


def format_status(s: dict[str, Any]) -> str:
    heard = heard_texts(s)
    lines = [f"run {s['run']}: alive {', '.join(s['alive']) or 'nobody'}"]
    lines += crash_loop_lines(s.get("crash_loops", {}))

    def row(name: str, text: str) -> None:
        lines.append(f"{text}; {heard[name]}" if name in heard else text)

    for service, text_of in SINGLE_ROWS:
        if service in s:
            row(f"{service}/0", text_of(s[service]))
    refusals = [
        f"{name} {sum(s[name]['rejected'].values())}"
        for name in SINGLES
        if s.get(name, {}).get("rejected")
    ] + [f"actor {a['id']} {sum(a['rejected'].values())}" for a in s["actors"] if a["rejected"]]
    if refusals:
        lines.append(
            f"refused peer messages (tfd status --json for the keys): {', '.join(refusals)}"
        )
    for a in s["actors"]:
        row(f"actor/{a['id']}", actor_row(a))
    lines += disk_lines(s)
    lines += [f"host {where}: {', '.join(names)}" for where, names in hosts(s).items()]
    shown = {*(f"{name}/0" for name in SINGLES), *(f"actor/{a['id']}" for a in s["actors"])}
    lines += [f"{name}: {text}" for name, text in heard.items() if name not in shown]
    if s.get("silent"):
        lines.append(f"alive but sent no status in time: {', '.join(s['silent'])}")
    lines += [f"unreadable status reply {why}" for why in s.get("unreadable", ())]
    return "\n".join(lines)


def crash_loop_lines(loops: dict[str, dict[str, Any]]) -> list[str]:
    """One line per service in a crash loop (``tfd status``'s ``crash_loops``)."""
    return [
        crashloop.crash_loop_line(
            name,
            crashloop.Loop(int(v.get("exits", 0)), bool(v.get("fatal"))),
            str(v.get("last_error", "")),
        )
        for name, v in sorted(loops.items())
    ]


def disk_lines(s: dict[str, Any]) -> list[str]:
    """One line per service that cannot write for want of space (``disk_full``)."""
    named: list[tuple[str, Any]] = [(n, s[n]) for n in ("replay", "learner") if n in s]
    named += [(f"actor {a['id']}", a) for a in s["actors"]]
    return [
        f"{name}: disk full, cannot write its {figs['disk_full'].replace(',', ', ')} "
        f"({int(figs.get('free_bytes', -1))} bytes free)"
        for name, figs in named
        if figs.get("disk_full")
    ]


def reopened(figures: dict[str, Any]) -> str:
    """``; session reopened N times`` where a service reopened its Zenoh session, else ``""``."""
    n = figures.get("sessions_reopened", 0)
    return f"; session reopened {n} time{'s' if n != 1 else ''}" if n else ""


def delivered(actor: dict[str, Any]) -> str:
    ago = float(actor.get("last_delivered_s", math.nan))
    return f"{ago:.1f} s ago" if math.isfinite(ago) else "never"


def status_json(s: dict[str, Any]) -> str:
    return json.dumps(s, indent=2)
