"""One run, one set of services: what ``tfd up`` and ``tfd join`` check before they write
anything into the run folder.

- **This run folder**: its supervisord (``supervisord.pid``) is alive: the run is up here.
- **The router's port** (``tfd up`` with its router): something already listens there. If the
  run's own services are alive behind it, the run is up on this box; otherwise another run's
  router holds the port. Either way the stack stops with that said: runs do not share a router
  that ``tfd up`` starts (give the second one another port with ``--connect``).
- **This router** (``tfd up --role actors``, ``tfd join``): nothing to refuse for the run's
  services, since joining them is the point; only the folder check applies.

Each refusal is a :class:`StartRefusedError` naming what is running and what to do.
:func:`free_space_warning` is the one check that only warns: the run folder's disk has less
free space than ``run.min_free_bytes``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import socket
from pathlib import Path

import zenoh

from common.bus import session_config
from common.config import Config
from common.diskspace import free_bytes
from common.run_record import RunPaths
from common.wire import Keys

TOKEN_WAIT_S = 2.0  # how long a look for the run's tokens behind a taken port lasts


class StartRefusedError(RuntimeError):
    """``tfd up`` or ``tfd join`` refused to start; the message says why and what to do."""


def supervisord_pid(paths: RunPaths) -> int | None:
    """The pid of the run folder's supervisord if it is alive, else None."""
    try:
        pid = int(paths.supervisord_pid.read_text().strip())
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            command = f.read()
    except (OSError, ValueError):
        return None
    return pid if b"supervisord" in command else None


def port_taken(endpoint: str) -> bool:
    """Whether something listens on the TCP (or, for QUIC, UDP) port of ``endpoint``."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    if not port.isdigit():
        return False
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    kind = socket.SOCK_DGRAM if proto == "quic" else socket.SOCK_STREAM
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not taken
        try:
            probe.bind(("" if host in ("0.0.0.0", "::") else host, int(port)))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def alive_behind(config: Config, endpoint: str) -> list[str]:
    """The run's liveliness tokens (``replay/0``, ``actor/3``, ...) seen through the router at
    ``endpoint``; empty when it cannot be reached or holds none."""
    keys = Keys(config.run.name)
    net = dataclasses.replace(config.network, connect=endpoint)
    alive: set[str] = set()
    prefix = f"{keys.prefix}/alive/"
    with contextlib.suppress(zenoh.ZError), zenoh.open(session_config(net, "observer")) as s:
        for reply in s.liveliness().get(f"{prefix}**", timeout=TOKEN_WAIT_S):
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr).removeprefix(prefix))
    return sorted(alive)


def check_start(config: Config, role: str, router: str, local_router: str) -> None:
    """Refuse (:class:`StartRefusedError`) a start that would make a second set of the run's
    services; ``router`` is the endpoint the stack's router listens on (role ``all``) and
    ``local_router`` how this host reaches it."""
    paths = RunPaths.of(config.run)
    run = config.run.name
    pid = supervisord_pid(paths)
    if pid is not None:
        raise StartRefusedError(
            f"run {run!r} is already up from {paths.dir} (its supervisord, pid {pid}, is "
            "alive): stop it first (Ctrl-C where it runs, or kill -TERM "
            f"{pid}); nothing was written"
        )
    if role != "all" or not port_taken(router):
        return
    alive = alive_behind(config, local_router)
    if alive:
        raise StartRefusedError(
            f"run {run!r} is already running behind the router at {router} (alive: "
            f"{', '.join(alive)}): a second set of its services would share its replay and "
            "learner; nothing was written"
        )
    raise StartRefusedError(
        f"the router's port at {router} is taken (another run's router?): give this run "
        "its own with --connect tcp/127.0.0.1:PORT; nothing was written"
    )


def free_space_warning(config: Config) -> str | None:
    """A line to print when the run folder's disk has less free space than
    ``run.min_free_bytes``, else None."""
    folder = Path(config.run.root_dir) / config.run.name
    free = free_bytes(folder)
    margin = config.run.min_free_bytes
    if 0 <= free < margin:
        return (
            f"only {free / 1e6:.0f} MB free on the disk of {folder} (run.min_free_bytes "
            f"{margin / 1e6:.0f} MB): the services say disk_full in tfd status once it is full"
        )
    return None
