"""``tfd slurm job``: the batch step of a run's job, on the head node (component 0).

At each start of the job (the first, and every one after a requeue) it:

1. finds the head: the first node of ``SLURM_JOB_NODELIST_HET_GROUP_0`` and its address
   (``NodeAddr`` in ``scontrol show node``), where the actors' nodes reach it;
2. writes the run's credentials (``tfd auth init`` naming that address and the node's name,
   a fresh CA and passwords each start, with the router's port) into ``<run folder>/auth``,
   mode 0700, on the shared file system; or takes the folder ``--auth-dir`` names as it is;
3. writes the resolved configuration to ``<run folder>/config.toml`` (the viewer off unless
   ``--set viewer.enabled=true``: a compute node's ports are seldom reachable);
4. starts ``tfd up --actors 0`` (router on TLS only, replay, learner, under supervisord, which
   restarts a service that dies), waits until the router's port accepts connections, then
   ``srun --het-group=1`` with one ``tfd slurm actor`` per task, each task's output in
   ``logs/actor-task-<rank>.log``.

On SIGTERM (the time limit's ``--signal=B:TERM@N``, ``scancel``, a requeue or a preemption)
it stops the run in ``tfd up``'s order: SIGTERM to the actors' step through ``scancel
--signal=TERM`` (never to ``srun`` itself: srun answers a SIGTERM by killing its tasks with
SIGKILL), so each actor delivers or spools its chunks; once that step has ended, SIGTERM to
supervisord: the learner writes its checkpoint, the replay its snapshot. A plain ``scancel``
also signals every process at once; each service's stop is the same either way. The next
start after a requeue resumes from the checkpoint, the snapshot and the replay's log, which
stay in the run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

from common import auth
from common import config as cfgmod
from common.bus import session_config
from common.config import Config, ConfigError
from common.run_record import RunPaths, write_config

log = logging.getLogger("tfd.slurm")
ROUTER_WAIT_S = 120.0  # the router's port open after `tfd up` started (imports, a TLS key)
HEAD_STOP_S = 90.0  # supervisord's stop: the learner's checkpoint, the replay's snapshot
ACTORS_STOP_S = 60.0  # beyond actor.drain_s: the actors' step after its SIGTERM
DEFAULTS = ("viewer.enabled=false",)


@dataclass(frozen=True)
class Head:
    name: str  # the node's Slurm name
    address: str  # its NodeAddr: where the other nodes reach it


def scontrol(*args: str) -> str:
    """``scontrol ARGS`` output; ConfigError naming the command when it fails."""
    out = subprocess.run(["scontrol", *args], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise ConfigError(f"scontrol {' '.join(args)}: {out.stderr.strip() or out.returncode}")
    return out.stdout


def head_node(env: Mapping[str, str]) -> Head:
    """The head from the job's environment and ``scontrol``.

    Raises:
        ConfigError: not inside a Slurm job (no node list), or scontrol fails.
    """
    nodes = env.get("SLURM_JOB_NODELIST_HET_GROUP_0") or env.get("SLURM_JOB_NODELIST")
    if not nodes:
        raise ConfigError("tfd slurm job runs as a job's batch step (no SLURM_JOB_NODELIST)")
    name = scontrol("show", "hostnames", nodes).split()[0]
    found = re.search(r"\bNodeAddr=(\S+)", scontrol("show", "node", "-o", name))
    return Head(name, found[1] if found else name)


def free_port() -> int:
    """A TCP port that nothing on this node listens on now."""
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        return int(s.getsockname()[1])


def credentials(run_dir: Path, given: str, head: Head, port: int) -> tuple[Path, str]:
    """The credentials folder and where the router listens (empty: as its ``router.json5``
    says, for a folder given as it is)."""
    if given:
        return Path(given).expanduser().resolve(), ""
    folder = run_dir / "auth"
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    folder.chmod(0o700)
    port = port or free_port()
    hosts = list(dict.fromkeys([head.address, head.name]))  # the address first: role files'
    auth.init(folder, hosts, port=port, force=True)
    return folder, f"tls/0.0.0.0:{port}"


def run_config(
    preset: str | None, file: Path | None, overrides: Sequence[str], extra: Sequence[str]
) -> Config:
    """Defaults < ``--preset``/``--config`` < ``--set`` < what the job sets itself."""
    return cfgmod.load(preset, file, [*DEFAULTS, *overrides, *extra])


def router_port(config: Config, listen: str) -> int:
    """The port the run's router listens on (``listen``, else its credentials' file)."""
    net = dataclasses.replace(config.network, listen=listen) if listen else config.network
    endpoints = json.loads(session_config(net, "router").get_json("listen/endpoints"))
    return int(str(endpoints[0]).rsplit(":", 1)[1])


def actor_endpoint(config: Config) -> str:
    """Where the actors reach the router: the actor's file of the credentials says it."""
    net = dataclasses.replace(config.network, connect="")
    return str(json.loads(session_config(net, "actor").get_json("connect/endpoints"))[0])


def wait_port(
    port: int, proc: subprocess.Popen[bytes], timeout_s: float, stop: threading.Event
) -> None:
    """Until ``port`` on this node accepts a TCP connection (or ``stop`` is set).

    Raises:
        ConfigError: ``proc`` (the head) ended first, or ``timeout_s`` passed.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        if proc.poll() is not None:
            raise ConfigError(f"the head's services ended ({proc.returncode}): see logs/*.log")
        with socket.socket() as s:
            s.settimeout(1.0)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    if not stop.is_set():
        raise ConfigError(f"the router's port {port} did not open within {timeout_s:g} s")


class JobStep:
    """The head's supervisord and the actors' step; :meth:`stop` ends them in order."""

    def __init__(self, config: Config, actors: int, retries: int, listen: str) -> None:
        self.config, self.actors, self.retries, self.listen = config, actors, retries, listen
        self.paths = RunPaths.of(config.run)
        self.head: subprocess.Popen[bytes] | None = None
        self.srun: subprocess.Popen[bytes] | None = None

    def start(self, stop: threading.Event) -> None:
        """The head, then (once its router listens, unless ``stop`` came first) the actors."""
        tfd = [sys.executable, "-m", "services.cli"]
        up = [*tfd, "up", "--config", str(self.paths.config), "--actors", "0"]
        up += ["--set", f"actor.actors={self.actors}"]
        self.head = subprocess.Popen([*up, *(["--connect", self.listen] if self.listen else [])])
        port = router_port(self.config, self.listen)
        wait_port(port, self.head, ROUTER_WAIT_S, stop)
        if stop.is_set():
            return
        log.info("router listening on port %d; starting %d actor tasks", port, self.actors)
        self.srun = subprocess.Popen([
            "srun", "--het-group=1", "--kill-on-bad-exit=0", "--open-mode=append",
            f"--output={self.paths.logs}/actor-task-%t.log",
            *tfd, "slurm", "actor", "--config", str(self.paths.config),
            "--connect", actor_endpoint(self.config), "--retries", str(self.retries),
        ])  # fmt: skip

    def ended(self) -> str:
        """Which part ended by itself (empty while both run)."""
        for name, proc in (("the head's services", self.head), ("the actors' step", self.srun)):
            if proc is not None and proc.poll() is not None:
                return f"{name} ended ({proc.returncode})"
        return ""

    def stop(self) -> int:
        """Actors first (their step's SIGTERM), then the head; 0 when both stopped cleanly."""
        job = os.environ.get("SLURM_JOB_ID", "")
        if self.srun is not None and self.srun.poll() is None and job:
            # every step but this batch step; a job Slurm is ending already makes scancel
            # wait, and its steps have the SIGTERM from Slurm itself
            with contextlib.suppress(subprocess.TimeoutExpired):
                subprocess.run(
                    ["scancel", "--signal=TERM", job], capture_output=True, check=False, timeout=5
                )
        drain = self.config.actor.drain_s + ACTORS_STOP_S
        codes = [wait_or_kill(self.srun, drain), 0]
        if self.head is not None and self.head.poll() is None:
            self.head.send_signal(signal.SIGTERM)
        codes[1] = wait_or_kill(self.head, HEAD_STOP_S)
        log.info("stopped: actors' step %s, head %s", *codes)
        return 0 if all(c in (0, -signal.SIGTERM) for c in codes) else 1


def wait_or_kill(proc: subprocess.Popen[bytes] | None, timeout_s: float) -> int:
    if proc is None:
        return 0
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        log.error("pid %d did not stop within %g s: killed", proc.pid, timeout_s)
        proc.kill()
        return proc.wait()


def main(
    run: str, actors: int, shared: Path, auth_dir: str, port: int, retries: int,
    preset: str | None, file: Path | None, overrides: Sequence[str], gpu: bool,
) -> int:  # fmt: skip
    """``tfd slurm job``; returns the batch step's exit status."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    head = head_node(os.environ)
    run_dir = shared.resolve() / run
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    folder, listen = credentials(run_dir, auth_dir, head, port)
    extra = [f"run.name={run}", f"run.root_dir={shared.resolve()}", f"network.auth_dir={folder}"]
    config = run_config(
        preset, file, [*(["learner.device=cuda"] if gpu else []), *overrides], extra
    )
    write_config(RunPaths.of(config.run), config)
    job = os.environ.get("SLURM_JOB_ID", "?")
    restarts = os.environ.get("SLURM_RESTART_COUNT", "0")
    log.info("job %s (start %d) of run %r: head %s (%s), credentials %s, %d actors",
             job, int(restarts) + 1, run, head.name, head.address, folder, actors)  # fmt: skip
    step, failed = JobStep(config, actors, retries, listen), False
    try:
        if not stop.is_set():
            step.start(stop)
        while not stop.wait(1.0):
            if why := step.ended():
                log.error("%s: stopping the run", why)
                failed = True
                break
        else:
            log.info("SIGTERM: stopping the actors, then the learner and the replay")
    finally:
        code = step.stop()
    return 1 if failed else code
