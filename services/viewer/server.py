"""The Rerun server: the Rerun CLI that ships in the ``rerun-sdk`` wheel, run as a child process
that serves the web viewer page (``viewer.web_port``) and the data (Rerun gRPC,
``viewer.grpc_port``, bounded by ``viewer.memory_limit``: the oldest data goes first).

Both ports are bound to ``viewer.host`` alone: the SDK's own web server would listen on every
interface. The child stays in the viewer's process group (Ctrl-C and supervisord stop and kill
the viewer as a group) and is sent SIGTERM when the viewer dies (Linux ``PR_SET_DEATHSIG``), so
it never outlives the viewer. An exit of the child within :data:`GROUP_STOP_S` of the viewer's
own stop is that stop (the group's signal reached both); any other exit is a failure, with its
reason, for the viewer to stop on.
"""

from __future__ import annotations

import ctypes
import importlib.util
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from common.config import ViewerConfig

log = logging.getLogger("tfd.viewer")
SERVER_START_S = 30.0  # how long the Rerun server may take to listen on both ports
SERVER_STOP_S = 5.0  # after SIGTERM, before SIGKILL
GROUP_STOP_S = 1.0  # a server exit this close to our own stop is that stop (a group signal)
PR_SET_DEATHSIG = 1  # prctl(2): the signal a child gets when its parent dies


def port_in_use(host: str, port: int, key: str) -> str | None:
    """Why ``viewer.<key>`` cannot be listened on, or None when it is free."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            return (
                f"cannot listen on {host}:{port} (viewer.{key}): {exc.strerror}; is another "
                f"viewer running? choose another with --set viewer.{key}=PORT"
            )
    return None


def connect_host(host: str) -> str:
    """The address this machine reaches a server bound to ``host`` at (a wildcard: loopback)."""
    return {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)


def rerun_cli() -> str:
    """The Rerun CLI binary of the ``rerun-sdk`` wheel (``RERUN_CLI_PATH`` overrides it, as for
    the wheel's ``rerun`` script). Run directly, not through that script: the script is a Python
    process that runs the binary as its own child and passes no SIGTERM on to it."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        return "rerun"  # not installed with the SDK: from PATH, if anywhere
    return str(Path(spec.origin).with_name("rerun"))


def _die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the child sent SIGTERM when this process dies (Linux
    ``PR_SET_DEATHSIG``), also by SIGKILL or a crash; ``None`` elsewhere. Strictly the signal
    comes when the forking thread ends: :meth:`RerunServer.start` is called on the main thread
    (by ``ViewerNode.serve``)."""
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up before the fork, not in the child
    parent, sigterm = os.getpid(), int(signal.SIGTERM)

    def arm() -> None:  # in the child, between fork and exec
        prctl(PR_SET_DEATHSIG, sigterm)
        if os.getppid() != parent:  # the parent died before the line above
            os._exit(1)

    return arm


def _exit_code(code: int) -> str:
    if code >= 0:
        return f"exited with code {code}"
    try:
        return f"was killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"was killed by signal {-code}"


class RerunServer:
    """The Rerun CLI as a child process: the web viewer page on ``viewer.web_port`` and the data
    (Rerun gRPC, which the page reads and the viewer logs to) on ``viewer.grpc_port``, both bound
    to ``viewer.host`` alone, keeping at most ``viewer.memory_limit`` of data. The child stays
    in this process's group (supervisord stops and kills the viewer as a group) and is sent
    SIGTERM if this process dies.

    Example::

        server = RerunServer(config.viewer)
        why = server.busy() or server.start(stop)   # None: listening on both ports
        rec.set_sinks(rr.GrpcSink(server.url))
        ...
        server.stop()
    """

    def __init__(self, vc: ViewerConfig) -> None:
        self.vc = vc
        self.proc: subprocess.Popen[bytes] | None = None

    def argv(self) -> list[str]:
        vc = self.vc
        argv = [
            rerun_cli(), "--serve-web", "--bind", vc.host, "--web-viewer-port", str(vc.web_port),
            "--port", str(vc.grpc_port), "--server-memory-limit", vc.memory_limit,
        ]  # fmt: skip
        if vc.host not in ("127.0.0.1", "localhost", "::1"):
            # Rerun lets only pages from localhost read the data: allow the page it serves too
            argv += ["--cors-allow-origin", f"http://{vc.host}:{vc.web_port}"]
        return argv

    @property
    def url(self) -> str:
        """Where the viewer logs to."""
        host = connect_host(self.vc.host)
        return f"rerun+http://{f'[{host}]' if ':' in host else host}:{self.vc.grpc_port}/proxy"

    def busy(self) -> str | None:
        """Why the server cannot listen on its ports (another viewer has one?), or None."""
        vc = self.vc
        return port_in_use(vc.host, vc.grpc_port, "grpc_port") or port_in_use(
            vc.host, vc.web_port, "web_port"
        )

    def start(self, stop: threading.Event) -> str | None:
        """Start the child and wait until it listens on both ports (or ``stop``); why it could
        not, or None."""
        argv = self.argv()
        try:
            # the preexec_fn is safe with threads: between fork and exec it calls prctl(2),
            # looked up before the fork, and getppid(2); it takes no lock
            arm = _die_with_parent()
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, preexec_fn=arm)  # noqa: PLW1509
        except OSError as exc:
            return f"cannot start the Rerun server {argv[0]}: {exc.strerror}"
        host, deadline = connect_host(self.vc.host), time.monotonic() + SERVER_START_S
        waiting = [self.vc.grpc_port, self.vc.web_port]
        while waiting and not stop.is_set():
            if (code := self.proc.poll()) is not None:
                return f"the Rerun server {_exit_code(code)} before it listened"
            if time.monotonic() > deadline:
                return f"the Rerun server did not listen on {host}:{waiting[0]} in time"
            try:
                socket.create_connection((host, waiting[0]), timeout=1.0).close()
                waiting.pop(0)
            except OSError:
                stop.wait(0.05)
        return None

    def exited(self) -> int | None:
        """The child's exit code once it has exited, else None."""
        return None if self.proc is None else self.proc.poll()

    def watch(self, stop: threading.Event) -> str | None:
        """Wait until the child exits on its own, and say why; None once ``stop`` is set,
        also when it is set within :data:`GROUP_STOP_S` of the exit (that exit is the stop)."""
        while (code := self.exited()) is None:
            if stop.wait(0.5):
                return None
        if stop.wait(GROUP_STOP_S):  # Ctrl-C and supervisord signal the whole group
            return None
        return f"the Rerun server (web viewer and data port) {_exit_code(code)}"

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after :data:`SERVER_STOP_S`."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=SERVER_STOP_S)
        except subprocess.TimeoutExpired:
            log.warning("the Rerun server did not stop in %g s: killed", SERVER_STOP_S)
            self.proc.kill()
            self.proc.wait()
