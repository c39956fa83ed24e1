"""``tfd up``, ``tfd router`` and ``tfd status``: the whole system under supervisord.

``tfd up`` resolves the configuration once into ``runs/<run>/config.toml``, writes
``runs/<run>/supervisord.conf`` with one program per service (router, replay, learner, N actors,
viewer, each ``tfd <service> --config runs/<run>/config.toml`` plus its network flags) and runs
supervisord in the foreground in its place: Ctrl-C or SIGTERM stops every service with SIGTERM
(the replay writes its snapshot, the learner its checkpoint), and a service that dies is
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
import os
import shlex
import signal
import sys
import time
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


def services(
    role: str,
    actors: int,
    first_actor: int,
    router: str,
    viewer: bool = True,
    auto_ids: bool = False,
    start_empty: bool = False,
) -> list[Service]:
    """What runs on this host: everything (``all``, with the viewer if asked) or only actors;
    ``start_empty``: the replay sets damaged files aside (``tfd replay --start-empty``)."""
    # empty (--role actors without --connect): network.connect, else the auth file's endpoint
    connect = ["--set", f"network.connect={local_endpoint(router)}"] if router else []
    out: list[Service] = []
    if role == "all":
        listen = ["--set", f"network.listen={router}"] if router else []
        out.append(Service("router", ["router", *listen], 10))
        empty = ["--start-empty"] if start_empty else []
        out.append(Service("replay", ["replay", *connect, *empty], 20))
        out.append(Service("learner", ["learner", *connect], 30))
        if viewer:
            out.append(Service("viewer", ["viewer", *connect], 50))
    for k in range(actors):
        if auto_ids:  # tfd join: each claims a free id, the one of its slot when it can
            out.append(
                Service(f"actor-{k}", ["actor", "--id", "auto", "--slot", str(k), *connect], 40)
            )
            continue
        ident = first_actor + k
        out.append(Service(f"actor-{ident}", ["actor", "--id", str(ident), *connect], 40))
    return out


def local_endpoint(endpoint: str) -> str:
    """How a service on the router's host reaches a router listening on ``endpoint``: a
    wildcard address (every interface) is reached on 127.0.0.1."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    return f"{proto}/127.0.0.1:{port}" if host in WILDCARDS else endpoint


def write_supervisor_config(
    config: Config,
    role: str,
    actors: int,
    first_actor: int,
    router: str,
    auto_ids: bool = False,
    start_empty: bool = False,
) -> Path:
    """Write ``config.toml`` and ``supervisord.conf`` into the run folder; returns the latter."""
    paths = RunPaths(RunPaths.of(config.run).dir.resolve())
    paths.logs.mkdir(parents=True, exist_ok=True)
    config_file = write_config(paths, config)
    parts = [HEADER.format(dir=paths.dir)]
    watcher = [sys.executable, "-m", "services.crashwatch", str(paths.dir)]
    parts.append(WATCHER.format(command=shlex.join(watcher), events=EVENTS))
    viewer = config.viewer.enabled
    listed = services(role, actors, first_actor, router, viewer, auto_ids, start_empty)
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


def up(
    config: Config,
    role: str,
    actors: int,
    first_actor: int,
    router: str,
    auto_ids: bool = False,
    start_empty: bool = False,
) -> int:
    """Replace this process with supervisord running the run's services in the foreground;
    1 (said on stderr, nothing written) when the run's services are up already or the
    router's port is taken (:func:`services.upguard.check_start`).

    Raises:
        ConfigError: the router's endpoint is refused (beyond loopback without TLS and
            authentication): said now, not in a log after supervisord's restarts.
    """
    if role == "all":
        session_config(dataclasses.replace(config.network, listen=router), "router")
    endpoint = router or ROUTER_ENDPOINT
    try:
        upguard.check_start(config, role, endpoint, local_endpoint(endpoint))
    except upguard.StartRefusedError as exc:
        print(f"tfd: {exc}", file=sys.stderr, flush=True)
        return 1
    if (warning := upguard.free_space_warning(config)) is not None:
        print(f"tfd up: warning: {warning}", file=sys.stderr, flush=True)
    path = write_supervisor_config(config, role, actors, first_actor, router, auto_ids, start_empty)
    count = len(services(role, actors, first_actor, router, config.viewer.enabled, auto_ids))
    print(f"tfd up: {count} services of run {config.run.name!r}; logs in {path.parent / 'logs'}; "
          "Ctrl-C stops them all", file=sys.stderr, flush=True)  # fmt: skip
    if role == "all" and config.viewer.enabled:
        print(f"tfd up: live view at {config.viewer.url}", file=sys.stderr, flush=True)
    os.execv(
        sys.executable, [sys.executable, "-m", "supervisor.supervisord", "-n", "-c", str(path)]
    )
    return 0  # not reached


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
    """Who is alive in the run and each service's figures; ``silent``: the alive services that
    sent no status in time, ``unreadable``: status replies that failed validation (key: why)."""
    keys = Keys(config.run.name)
    out: dict[str, Any] = {"run": config.run.name, "alive": [], "actors": []}
    answered: set[str] = set()
    unreadable: list[str] = []
    with zenoh.open(session_config(config.network)) as session:
        alive: set[str] = set()

        def read_alive() -> None:
            for reply in session.liveliness().get(f"{keys.prefix}/alive/**", timeout=1.0):
                if reply.ok is not None:
                    alive.add(str(reply.ok.key_expr).removeprefix(f"{keys.prefix}/alive/"))

        deadline = time.monotonic() + timeout_s  # the session connects in the background
        while not alive and time.monotonic() < deadline:
            read_alive()
            if not alive:
                time.sleep(0.2)
        for reply in bus.ask_status(session, f"{keys.prefix}/status/**", timeout_s):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            answered.add(key.removeprefix(f"{keys.prefix}/status/"))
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
    out["silent"] = sorted(alive - answered)
    out["unreadable"] = unreadable
    # kept by the run's crash-loop watcher (tfd up on this host): service -> exits, fatal,
    # last_error
    out["crash_loops"] = crashloop.read_loops(RunPaths.of(config.run).crash_loops)
    out["actors"].sort(key=lambda a: a.get("id", 0))
    return out


def figures(msg: Status) -> dict[str, Any]:
    """A service's status as ``tfd status`` shows it: whole numbers as integers, an actor's id
    as ``id``; the replay's rejection counts are left out."""
    fields = asdict(msg)
    fields.pop("rejections", None)
    named = {"id" if k == "actor" else k: v for k, v in fields.items()}
    return {
        k: int(v) if isinstance(v, int | float) and float(v).is_integer() else v
        for k, v in named.items()
    }


def lag_text(figures: dict[str, Any], versions_key: str, seconds_key: str) -> str:
    """A p95 policy lag, in versions and seconds, as ``tfd status`` shows it."""
    versions = float(figures.get(versions_key, math.nan))
    seconds = float(figures.get(seconds_key, math.nan))
    if not math.isfinite(versions):
        return "policy lag not measured yet"
    timed = f", {seconds:.1f} s" if math.isfinite(seconds) else ""
    return f"policy lag p95 {versions:.1f} versions{timed}"


def policy_lag(learner: dict[str, Any]) -> str:
    """The learner's: the age of the rows it trains on."""
    return lag_text(learner, "lag_versions_p95", "lag_s_p95")


def hosts(s: dict[str, Any]) -> dict[str, list[str]]:
    """``host (address)``: the services that answered from it."""
    out: dict[str, list[str]] = {}
    named: list[tuple[str, Any]] = [(n, s[n]) for n in ("replay", "learner", "viewer") if n in s]
    named += [(f"actor/{a['id']}", a) for a in s["actors"]]
    for name, figs in named:
        where = f"{figs.get('host') or '?'} ({figs.get('address') or '?'})"
        out.setdefault(where, []).append(name)
    return out


def format_status(s: dict[str, Any]) -> str:
    lines = [f"run {s['run']}: alive {', '.join(s['alive']) or 'nobody'}"]
    lines += crash_loop_lines(s.get("crash_loops", {}))
    if "replay" in s:
        r = s["replay"]
        lines.append(
            f"replay: size {r['size']}, inserted {r['inserted']}, sampled {r['sampled']}; "
            f"arriving experience {lag_text(r, 'insert_lag_versions_p95', 'insert_lag_s_p95')}"
        )
    if "learner" in s:
        ln = s["learner"]
        lines.append(
            f"learner: updates {ln['updates']}, weights v{ln['weights_version']}, {policy_lag(ln)}"
            f"{reopened(ln)}"
        )
    if "viewer" in s:
        v = s["viewer"]
        lines.append(f"viewer: {v['drawn']} messages drawn, {v['dropped']} dropped")
    refusals = [
        f"{name} {sum(s[name]['rejected'].values())}"
        for name in ("replay", "learner", "viewer")
        if s.get(name, {}).get("rejected")
    ] + [f"actor {a['id']} {sum(a['rejected'].values())}" for a in s["actors"] if a["rejected"]]
    if refusals:
        lines.append(
            f"refused peer messages (tfd status --json for the keys): {', '.join(refusals)}"
        )
    for a in s["actors"]:
        lines.append(
            f"actor {a['id']}: {a['env_steps']} env steps ({a['steps_per_s']:.1f}/s), "
            f"{a['episodes']} episodes, weights v{a['weights_version']}; sender {a['state']}, "
            f"{a['buffered']} buffered, last delivered {delivered(a)}, "
            f"waited {a['throttled_s']:.0f} s on the limiter and "
            f"{a['outage_s']:.0f} s on outages, {a['dropped']} dropped; replay answered "
            f"{a['duplicates']} duplicates, refused {a['refused']} and {a['stale']} stale"
            f"{reopened(a)}"
        )
    lines += disk_lines(s)
    lines += [f"host {where}: {', '.join(names)}" for where, names in hosts(s).items()]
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
