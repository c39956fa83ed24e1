"""A real Slurm cluster on one machine, for the tests: munged, slurmctld and three slurmd.

Each slurmd runs in a host of :mod:`bench.netns` (its own network namespace and address,
``NodeAddr``), so the head node and the actor nodes reach each other over a real network, as
on a cluster, and the test process on the bridge plays the login node. Everything is private
to one :class:`SlurmCluster`: its own munge key and socket, ``slurm.conf``, state and spool
folders under a temporary folder, and free ports for slurmctld and the slurmds; nothing is
written outside it and no system service is touched.

Configured for a machine without systemd: ``ProctrackType=proctrack/linuxproc`` (a step's
processes are found by their parentage), ``TaskPlugin=task/none``, no accounting, no cgroup
use. slurmd 22.05 still loads its cgroup plugin at start and refuses to start where
``/sys/fs/cgroup`` holds no hierarchy, and ``ip netns exec`` mounts a fresh ``/sys`` without
one; so each slurmd starts through :data:`MOUNT_CGROUPS`, which mounts the root namespace's
hierarchies again inside the namespace's own mount namespace (nothing outside it changes).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

from bench.harness import free_port
from bench.netns import Host, Network
from bench.netns import unavailable as netns_unavailable

BINARIES = ("slurmctld", "slurmd", "sbatch", "scontrol", "squeue", "scancel", "munged")
NODES = ("n1", "n2", "n3")
NODE_CPUS = 4  # declared per node (SlurmdParameters=config_overrides: more than the box has)
# Rebuild /sys/fs/cgroup inside a namespace as the root namespace has it: "$1" is the list of
# mounts (type, options, path; one per line), then the command
MOUNT_CGROUPS = """
echo "$1" | while read -r kind opts path; do
  [ -n "$path" ] || continue
  mkdir -p "$path" && mount -t "$kind" -o "$opts" "$kind" "$path" || exit 1
done
shift
exec "$@"
"""


def unavailable() -> str | None:
    """Why a cluster cannot be made here (None when it can): a reason to skip."""
    missing = [b for b in BINARIES if not Path(binary(b)).exists()]
    if missing:
        return f"Slurm or munge is not installed ({', '.join(missing)}; `make test` installs them)"
    return netns_unavailable()


def cgroup_mounts() -> str:
    """The root namespace's mounts under /sys/fs/cgroup, in order, as MOUNT_CGROUPS reads them."""
    lines = []
    for line in Path("/proc/self/mounts").read_text().splitlines():
        _, path, kind, opts, *_ = line.split()
        if path.startswith("/sys/fs/cgroup") and kind in ("tmpfs", "cgroup", "cgroup2"):
            lines.append(f"{kind} {opts} {path}")
    return "\n".join(lines)


def binary(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


class SlurmCluster:
    """munged and slurmctld on this host (the bridge's address), slurmd ``n1``-``n3`` in hosts."""

    def __init__(self, tmp: Path, network: Network) -> None:
        self.tmp, self.network = tmp, network
        self.hosts: dict[str, Host] = {name: network.host(name) for name in NODES}
        self.conf = tmp / "slurm.conf"
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}
        self.procs: list[subprocess.Popen[bytes]] = []
        self.munge_socket = tmp / "munge" / "munge.socket"
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        self._munge()
        self._write_conf()
        ctl = [binary("slurmctld"), "-D", "-i", "-f", str(self.conf)]
        self.procs.append(self._popen(ctl, "slurmctld"))
        for name, host in self.hosts.items():
            slurmd = [binary("slurmd"), "-D", "-N", name, "-f", str(self.conf)]
            argv = ["sh", "-c", MOUNT_CGROUPS, "sh", cgroup_mounts(), *slurmd]
            self.procs.append(self._popen(host.argv(argv), f"slurmd-{name}"))

    def _popen(self, argv: list[str], name: str, **kwargs: object) -> subprocess.Popen[bytes]:
        with open(self.tmp / f"{name}.out", "ab") as out:
            return subprocess.Popen(  # type: ignore[call-overload, no-any-return]
                argv, stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=self.env,
                start_new_session=True, **kwargs,
            )  # fmt: skip

    def _munge(self) -> None:
        """A munged of our own: a new key (0400, owned by munge) and a socket in ``tmp``;
        munged runs as the munge user and checks those modes itself."""
        folder = self.tmp / "munge"
        folder.mkdir(mode=0o755)
        key = folder / "munge.key"
        key.write_bytes(secrets.token_bytes(1024))
        shutil.chown(folder, "munge", "munge")
        shutil.chown(key, "munge", "munge")
        key.chmod(0o400)
        files = [f"--key-file={key}", f"--socket={self.munge_socket}"]
        files += [f"--{kind}-file={folder}/munged.{kind}" for kind in ("pid", "log", "seed")]
        argv = [binary("munged"), "--foreground", *files]
        self.procs.append(self._popen(argv, "munged", user="munge", group="munge"))
        deadline = time.monotonic() + 30
        while not self.munge_socket.exists():
            assert time.monotonic() < deadline, (folder / "munged.log").read_text(errors="replace")
            time.sleep(0.1)

    def _write_conf(self) -> None:
        state, spool = self.tmp / "state", self.tmp / "spool"
        state.mkdir()
        for name in NODES:
            (spool / name).mkdir(parents=True)
        controller = socket.gethostname().split(".")[0]
        lines = [
            "ClusterName=tfdtest",
            f"SlurmctldHost={controller}({self.network.address})",
            f"SlurmctldPort={free_port()}",
            f"SlurmdPort={free_port()}",
            "SlurmUser=root",
            "SlurmdUser=root",
            "AuthType=auth/munge",
            "CredType=cred/munge",
            # a requeued job waits cred_expire before it starts again (120 s by default)
            f"AuthInfo=socket={self.munge_socket},cred_expire=10",
            f"StateSaveLocation={state}",
            f"SlurmdSpoolDir={spool}/%n",
            f"SlurmctldPidFile={self.tmp}/slurmctld.pid",
            f"SlurmdPidFile={self.tmp}/slurmd-%n.pid",
            f"SlurmctldLogFile={self.tmp}/slurmctld.log",
            f"SlurmdLogFile={self.tmp}/slurmd-%n.log",
            "ProctrackType=proctrack/linuxproc",
            "TaskPlugin=task/none",
            "JobAcctGatherType=jobacct_gather/none",
            "AccountingStorageType=accounting_storage/none",
            "JobCompType=jobcomp/none",
            "MpiDefault=none",
            "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_CPU",
            "SchedulerType=sched/backfill",
            # heterogeneous jobs start from the backfill scheduler: pass every second
            "SchedulerParameters=bf_interval=1,sched_interval=1",
            "SlurmdParameters=config_overrides",
            "ReturnToService=2",
            *(
                f"NodeName={name} NodeAddr={host.address} CPUs={NODE_CPUS} RealMemory=1000"
                for name, host in self.hosts.items()
            ),
            "PartitionName=main Nodes=ALL Default=YES MaxTime=INFINITE State=UP",
        ]
        self.conf.write_text("\n".join(lines) + "\n")

    # ------------------------------------------------------------------ asking Slurm
    def run(self, *argv: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
        """A Slurm command from the login node (this host)."""
        return subprocess.run(
            list(argv), env=self.env, capture_output=True, text=True, timeout=timeout_s,
            check=False,
        )  # fmt: skip

    def wait_ready(self, timeout_s: float = 120) -> None:
        """Until every node is idle in ``sinfo``."""
        deadline = time.monotonic() + timeout_s
        while True:
            shown = self.run("sinfo", "-h", "-N", "-o", "%N %t").stdout.split("\n")
            idle = {line.split()[0] for line in shown if line.endswith("idle")}
            if idle >= set(NODES):
                return
            assert time.monotonic() < deadline, f"nodes not idle: {shown}\n{self.logs()}"
            time.sleep(0.5)

    def job(self, job: str) -> dict[str, str]:
        """``scontrol show job`` of the job's first component, as a map (empty once gone)."""
        shown = self.run("scontrol", "show", "job", "-o", job).stdout.split("\n")[0]
        return dict(item.split("=", 1) for item in shown.split() if "=" in item)

    def nudge(self, job: str) -> None:
        """Start a pending job that waits for nothing but the scheduler: heterogeneous jobs
        start only from the backfill scheduler, which passes only when something changed (a
        job, a node, a partition). On a cluster in use that is every few seconds; on this idle
        one a requeued job whose BeginTime has passed could wait minutes. A job update (a
        comment) is such a change."""
        shown = self.job(job)
        if shown.get("JobState") == "PENDING" and shown.get("Reason") != "BeginTime":
            self.run("scontrol", "update", f"JobId={job}", "Comment=scheduler-pass")

    def node_processes(self) -> dict[str, list[str]]:
        """Every process of each node other than its slurmd: its command line."""
        out: dict[str, list[str]] = {}
        for name, host in self.hosts.items():
            for pid in host.pids():
                with contextlib.suppress(OSError):
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                    if "slurmd -D -N" not in cmd:
                        out.setdefault(name, []).append(f"{pid}: {cmd.strip()}")
        return out

    def logs(self, chars: int = 3000) -> str:
        parts = []
        for path in sorted(self.tmp.glob("*.log")) + sorted(self.tmp.glob("*.out")):
            parts.append(f"--- {path.name}\n{path.read_text(errors='replace')[-chars:]}")
        return "\n".join(parts)

    def close(self) -> None:
        """SIGTERM to every daemon, SIGKILL to what is left after 10 s."""
        for proc in reversed(self.procs):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for proc in self.procs:
            try:
                proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
