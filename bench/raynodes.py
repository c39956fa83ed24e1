"""Ray nodes in the hosts of :mod:`bench.netns`: a real multi-node Ray cluster on one machine.

Each node is ``ray start --block`` inside its host's network namespace *and* a PID and mount
namespace of its own (``unshare --pid --fork --mount-proc``): ``ray stop`` finds Ray's
processes by name in ``/proc``, so only there does ``ray stop --force`` run on one node (it
would end every Ray process of the machine otherwise), and the node's processes all die with
it. Each node has its own ``--temp-dir``, token auth on (``RAY_AUTH_MODE=token``, the token in
a 0600 file), its CPUs and object store set, the dashboard and the log monitor off (as
docs/clusters.md starts nodes) and every port Ray listens on
fixed (:data:`PORTS`), so a test can hold what listens against that list.

Example::

    with Network() as net:
        head = RayNode.start(net.host("a"), tmp, head=None, cpus=2)
        worker = RayNode.start(net.host("b"), tmp, head=head, cpus=2)
        head.run(["tfd", "ray", "up", ...])
        worker.stop_hard()
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from bench.netns import Host

GCS_PORT = 6379
# every port a node of these tests listens on, by what listens there (docs/operations.md)
PORTS = {
    6379: "GCS (head)", 6380: "raylet (node manager)", 6381: "object manager",
    6382: "dashboard agent (HTTP)", 6383: "dashboard agent (gRPC)", 6384: "runtime env agent",
    6385: "metrics export", 10001: "Ray client server (head)", 44217: "autoscaler metrics (head)",
    44227: "dashboard metrics (head)",
}  # fmt: skip
WORKER_PORTS = range(10002, 10101)  # one per worker process
OBJECT_STORE_BYTES = 80_000_000
RESOURCE = "tfd_run_folder"


def node_flags(address: str, cpus: int, temp_dir: Path) -> list[str]:
    """What every node of this module is started with."""
    return [
        f"--node-ip-address={address}", f"--num-cpus={cpus}", "--num-gpus=0",
        f"--object-store-memory={OBJECT_STORE_BYTES}", f"--temp-dir={temp_dir}",
        "--disable-usage-stats", "--include-log-monitor=false", "--node-manager-port=6380",
        "--object-manager-port=6381",
        "--dashboard-agent-listen-port=6382", "--dashboard-agent-grpc-port=6383",
        "--runtime-env-agent-port=6384", "--metrics-export-port=6385",
        f"--min-worker-port={WORKER_PORTS.start}", f"--max-worker-port={WORKER_PORTS.stop - 1}",
    ]  # fmt: skip


def token_env(folder: Path) -> dict[str, str]:
    """The environment of every Ray process here: token auth on, the token in a 0600 file
    (made once per folder), Ray's workers at the node's priority (Ray's default is nice +15,
    which would flatten the services' own priorities), the venv's commands first on PATH."""
    token = folder / "ray-token"
    if not token.exists():
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(token, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.write(fd, secrets.token_hex(32).encode())
        os.close(fd)
    bin_dir = str(Path(sys.executable).parent)
    return {
        **os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_DEDUP_LOGS": "0", "RAY_USAGE_STATS_ENABLED": "0", "RAY_worker_niceness": "0",
        "PATH": f"{bin_dir}:{os.environ.get('PATH', '')}",
    }  # fmt: skip


@dataclass
class RayNode:
    """One Ray node: its host, ``ray start --block`` (the namespace's first process) and its
    log."""

    host: Host
    proc: subprocess.Popen[bytes]
    log: Path
    env: dict[str, str]
    temp: Path  # Ray's --temp-dir (its sessions' sockets and logs)

    @classmethod
    def start(
        cls, host: Host, tmp: Path, head: RayNode | None, cpus: int, resources: str = ""
    ) -> RayNode:
        """``ray start`` on ``host``: the head (``head`` None, with the run-folder resource
        unless ``resources`` says otherwise) or a worker joining ``head``."""
        env = token_env(tmp)
        temp = Path("/tmp") / f"tfr{os.getpid()}{host.name}"  # short: Ray's socket paths
        flags = node_flags(host.address, cpus, temp)
        if head is None:
            held = resources or json.dumps({RESOURCE: 1})
            flags += ["--head", f"--port={GCS_PORT}", "--include-dashboard=false",
                      "--ray-client-server-port=10001", f"--resources={held}"]  # fmt: skip
        else:
            flags += [f"--address={head.host.address}:{GCS_PORT}"]
        inside = ["unshare", "--uts", "--pid", "--fork", "--mount-proc", "--",
                  "sh", "-c", 'hostname "$0" && exec "$@"', f"host-{host.name}"]  # fmt: skip
        log = tmp / f"ray-{host.name}.log"
        with open(log, "ab") as out:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", host.ns, *inside, str(Path(sys.executable).parent /
                 "ray"), "start", "--block", *flags],
                stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=env,
                start_new_session=True,
            )  # fmt: skip
        return cls(host, proc, log, env, temp)

    def init_pid(self) -> int:
        """The node's first process (pid 1 inside its PID namespace), as this machine sees it."""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
            found = children.read_text().split() if children.exists() else []
            if found:
                return int(found[0])
            time.sleep(0.1)
        raise RuntimeError(f"node {self.host.name}: ray start never started\n{self.said()}")

    def argv(self, argv: Sequence[str]) -> list[str]:
        """``argv`` as run on this node: in its network, PID, mount and UTS namespaces."""
        return ["nsenter", "-t", str(self.init_pid()), "-n", "-p", "-m", "-u", "--", *argv]

    def run(
        self, argv: Sequence[str], timeout_s: float = 180, env: dict[str, str] | None = None
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` on this node to its end, with the node's environment (Ray's token) or
        ``env``."""
        return subprocess.run(
            self.argv(argv), capture_output=True, text=True, timeout=timeout_s, check=False,
            env=self.env if env is None else env,
        )  # fmt: skip

    def nodes_alive(self) -> int:
        """How many nodes ``ray status`` on this node counts active."""
        shown = self.run([str(Path(sys.executable).parent / "ray"), "status"], timeout_s=60)
        active = shown.stdout.split("Active:", 1)[-1].split("Pending:", 1)[0]
        return len(re.findall(r"^\s*\d+ node_[0-9a-f]+", active, re.MULTILINE))

    def stop_hard(self) -> subprocess.CompletedProcess[str]:
        """``ray stop --force`` on this node only (its own PID namespace)."""
        return self.run([str(Path(sys.executable).parent / "ray"), "stop", "--force"], 60)

    def said(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def remove(self) -> None:
        """End every process of the node (its host's namespace) and remove its temp dir."""
        self.host.kill_all()
        shutil.rmtree(self.temp, ignore_errors=True)
