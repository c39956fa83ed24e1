"""The Ray actor that owns one service's process: ``tfd/<run>/<service>``.

Its constructor writes the run's configuration into the run folder on its node, starts
``tfd <service> --config <run folder>/config.toml ...`` (its output appended to
``<run folder>/logs/<service>.log``, as under ``tfd up``) and watches it. The service runs in a
process of its own rather than inside the Ray worker: it keeps its own signal handling (SIGTERM
is its clean stop), its own Zenoh session (whose runtime must not share a process with Ray's
threads and forks), its priorities and its simulators' child process, exactly as under
supervisord; the owner is only its supervisor.

- The service exits on its own (a crash, SIGKILL, out of memory): the owner exits with it, and
  Ray (``max_restarts=-1``) starts the actor again, which starts the service again.
- The owner's worker is killed (``ray stop --force``, a lost node): the kernel kills the
  service (:mod:`services.ray.launch`), so none outlives its actor.
- :meth:`ServiceOwner.stop`: SIGTERM, as ``tfd up`` stops a service (actors drain, the learner
  checkpoints, the replay snapshots), SIGKILL after ``timeout_s``.
- The service stays in its worker's session, as supervisord's programs stay in supervisord's:
  where Linux groups the scheduling by session (autogroup), a node's services share one share
  of the CPU, as a ``tfd up`` host's do, rather than one each.

Only paths, the service's arguments and the configuration's TOML reach the owner (Ray keeps
them in its GCS): credentials stay files on the node, named by ``network.auth_dir``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import ray

from services.ray.placement import NODE_IP

SECRET_ENV = ("RAY_AUTH_TOKEN",)  # Ray's token never reaches a service's environment


def write_if_changed(path: Path, text: str) -> None:
    """``text`` into ``path`` by a rename, so a reader never sees half of it."""
    if path.exists() and path.read_text() == text:
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


@ray.remote
class ServiceOwner:
    """One service's process, started in the constructor and watched until :meth:`stop`."""

    def __init__(self, run_dir: str, service: str, args: list[str], config_toml: str) -> None:
        self.service = service
        self.node_ip: str = ray.util.get_node_ip_address()  # type: ignore[no-untyped-call]
        self.restarted = bool(ray.get_runtime_context().was_current_actor_reconstructed)
        folder = Path(run_dir)
        (folder / "logs").mkdir(parents=True, exist_ok=True)
        config_file = folder / "config.toml"
        write_if_changed(config_file, config_toml)
        self.config_toml = config_toml
        argv = [a.replace(NODE_IP, self.node_ip) for a in args]
        command = [sys.executable, "-m", "services.cli", *argv, "--config", str(config_file)]
        env = {k: v for k, v in os.environ.items() if k not in SECRET_ENV}
        self._stopping = False
        with open(folder / "logs" / f"{service}.log", "ab") as log:
            log.write(self._banner().encode())
            log.flush()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.ray.launch", str(os.getpid()), "--", *command],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
            )  # fmt: skip  # the raylet's session: one share of the CPU for the node's services
        self.log = folder / "logs" / f"{service}.log"
        threading.Thread(target=self._watch, name="watch", daemon=True).start()

    def _banner(self) -> str:
        again = " again (its Ray actor restarted)" if self.restarted else ""
        when = time.strftime("%Y-%m-%d %H:%M:%S")
        line = f"{when} tfd ray: {self.service} starting{again} on {self.node_ip}\n"
        above = os.getpriority(os.PRIO_PROCESS, 0) - os.getpriority(os.PRIO_PROCESS, os.getppid())
        if above > 0:  # the raylet's RAY_worker_niceness (Ray's default: 15)
            line += (f"tfd ray: warning: {self.service} runs at nice +{above} against its node "
                     "(start the node with RAY_worker_niceness=0, or the services' own priorities "
                     "are flattened)\n")  # fmt: skip
        return line

    def _watch(self) -> None:
        """The service ended without :meth:`stop`: end the actor, for Ray to restart it."""
        code = self.proc.wait()
        if self._stopping:
            return
        with open(self.log, "a") as log:
            log.write(f"tfd ray: {self.service} exited with {code}; its Ray actor exits so "
                      "that Ray starts both again\n")  # fmt: skip
        os._exit(1)

    def where(self) -> dict[str, Any]:
        """The node and process this service runs on."""
        return {
            "service": self.service, "node_ip": self.node_ip, "host": socket.gethostname(),
            "node_id": ray.get_runtime_context().get_node_id(), "pid": self.proc.pid,
            "restarted": self.restarted, "running": self.proc.poll() is None,
        }  # fmt: skip

    def config(self) -> str:
        """The run's configuration as this owner was given it (for ``tfd ray scale``)."""
        return self.config_toml

    def stop(self, timeout_s: float) -> int:
        """SIGTERM the service and wait for it; SIGKILL after ``timeout_s``. Its exit status."""
        self._stopping = True
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()
