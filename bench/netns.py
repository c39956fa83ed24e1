"""Several hosts on one machine: one Linux network namespace per host, all on one bridge.

A :class:`Network` makes a bridge in the root namespace with the address ``10.77.K.254/24`` (the
test process itself is a host there: it reaches every host as if from another machine), and
:meth:`Network.host` makes a host: a namespace with ``lo`` up and one end of a veth pair, named
``eth0``, with the address ``10.77.K.N/24``; the other end is enslaved to the bridge. ``K`` is
0 unless another network of this kind is up (a parallel or leftover run), so two never share a
subnet. A host runs commands inside its namespace (``ip netns exec``), with a host name of its
own where ``unshare --uts`` works. :meth:`Host.cut` takes the host's link down at the bridge (a
partition: the host keeps its address and its local traffic, nothing reaches the others) and
:meth:`Host.heal` brings it back.

Names carry the creating process's pid (``tfd-<pid>-<n>-<host>``, bridge ``tb<pid>x<n>``, veth
``tv<pid>x<n><host>``), so :func:`sweep_leftovers` can remove what a killed run left behind
without touching a live one. :meth:`Network.close` kills every process in every host's
namespace (``ip netns pids``, by pid) and removes the namespaces and links; it runs in a
fixture's finalizer, after failures too.

Example::

    with Network() as net:
        a, b = net.host("a"), net.host("b")
        proc = b.popen(["python", "-c", "print(1)"], tmp / "b.log")
        b.cut(); b.heal()
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

SUBNET = "10.77"  # hosts are 10.77.K.N/24, the bridge (this process's side) 10.77.K.254
BRIDGE_ADDRESS = 254
LOCK = Path(tempfile.gettempdir()) / "tfd-multihost.lock"  # subnet allocation across runs
NS_PATTERN = re.compile(r"^tfd-(\d+)-(\d+)-[a-z0-9]+$")
LINK_PATTERN = re.compile(r"^t[bv](\d+)x\d+[a-z0-9]*$")
_serial = itertools.count()


class NetnsError(RuntimeError):
    """An ``ip`` command failed; the message has its command line and stderr."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """``ip ARGS...``; raises :class:`NetnsError` on failure when ``check``."""
    out = subprocess.run(["ip", *args], capture_output=True, text=True, check=False, timeout=30)
    if check and out.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {out.stderr.strip() or out.returncode}")
    return out


def unavailable() -> str | None:
    """Why hosts cannot be made on this machine (None when they can): a reason to skip."""
    if os.geteuid() != 0:
        return "network namespaces need root (run the multihost tests as root)"
    if shutil.which("ip") is None:
        return "network namespaces need iproute2's `ip` command"
    probe = f"tfd-{os.getpid()}-{next(_serial)}-probe"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    try:
        link = ip("-n", probe, "link", "set", "lo", "up", check=False)
        if link.returncode != 0:
            return f"cannot configure a network namespace: {link.stderr.strip()}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


def uts_available() -> bool:
    """Whether ``unshare --uts`` can give a command a host name of its own."""
    if shutil.which("unshare") is None:
        return False
    out = subprocess.run(
        ["unshare", "--uts", "--", "hostname", "tfd-probe"],
        capture_output=True, check=False, timeout=10,
    )  # fmt: skip
    return out.returncode == 0


def alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, killed but not yet reaped, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def namespace_pids(ns: str) -> list[int]:
    """Every process in namespace ``ns`` (``ip netns pids``)."""
    out = ip("netns", "pids", ns, check=False)
    return [int(p) for p in out.stdout.split() if p.isdigit()]


def kill_namespace(ns: str, timeout_s: float = 10.0) -> list[int]:
    """SIGKILL every process in ``ns``, by pid, until none is left; returns those killed."""
    killed: list[int] = []
    deadline = time.monotonic() + timeout_s
    while pids := namespace_pids(ns):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        if time.monotonic() > deadline:
            raise NetnsError(f"processes {pids} of {ns} survive SIGKILL")
        time.sleep(0.1)
    return killed


def sweep_leftovers() -> list[str]:
    """Remove the namespaces and links of networks whose creating process is gone (a run
    killed before its finalizer ran); returns what was removed."""
    removed: list[str] = []
    listed = ip("netns", "list", check=False).stdout.split("\n")
    for line in listed:
        name = line.split(" ", 1)[0]
        match = NS_PATTERN.match(name)
        if match and not alive(int(match.group(1))):
            kill_namespace(name)
            ip("netns", "del", name, check=False)
            removed.append(name)
    for line in ip("-o", "link", "show", check=False).stdout.splitlines():
        name = line.split(":")[1].strip().split("@", 1)[0] if ":" in line else ""
        match = LINK_PATTERN.match(name)
        if match and not alive(int(match.group(1))):
            ip("link", "del", name, check=False)
            removed.append(name)
    return removed


@contextlib.contextmanager
def _allocation_lock() -> Iterator[None]:
    with open(LOCK, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _free_subnet() -> int:
    """The lowest K such that no address of the root namespace is in 10.77.K.0/24."""
    shown = ip("-o", "-4", "addr").stdout
    used = {int(m) for m in re.findall(rf"inet {re.escape(SUBNET)}\.(\d+)\.", shown)}
    for k in range(256):
        if k not in used:
            return k
    raise NetnsError(f"every subnet {SUBNET}.K.0/24 is taken")


@dataclass
class Host:
    """One host: a namespace with its address on the bridge."""

    name: str  # "a", "b", ...
    ns: str  # the namespace
    veth: str  # the bridge's end of its link (what cut/heal take down and up)
    address: str  # its IPv4 address
    hostname: str | None  # its host name, where unshare --uts works

    def argv(self, argv: Sequence[str]) -> list[str]:
        """``argv`` as run inside this host (its namespace and its host name)."""
        inside = ["ip", "netns", "exec", self.ns]
        if self.hostname is None:
            return [*inside, *argv]
        # unshare --uts: a UTS namespace of its own; sh sets the name, then becomes argv
        script = 'hostname "$0" && exec "$@"'
        return [*inside, "unshare", "--uts", "--", "sh", "-c", script, self.hostname, *argv]

    def popen(self, argv: Sequence[str], log: Path) -> subprocess.Popen[bytes]:
        """Start ``argv`` in this host, stdout and stderr appended to ``log``; the process is
        ``argv`` itself (every wrapper execs), in a session of its own."""
        with open(log, "ab") as out:
            return subprocess.Popen(
                self.argv(argv), stdout=out, stderr=out, stdin=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip

    def run(self, argv: Sequence[str], timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in this host to its end; its output captured."""
        return subprocess.run(
            self.argv(argv), capture_output=True, text=True, timeout=timeout_s, check=False
        )

    def cut(self) -> None:
        """Partition: take the host's link down at the bridge."""
        ip("link", "set", self.veth, "down")

    def heal(self) -> None:
        """Bring the host's link back up."""
        ip("link", "set", self.veth, "up")

    def pids(self) -> list[int]:
        return namespace_pids(self.ns)

    def kill_all(self) -> list[int]:
        """SIGKILL every process of this host."""
        return kill_namespace(self.ns)


class Network:
    """A bridge and its hosts; :meth:`close` removes them and kills what runs in them."""

    def __init__(self) -> None:
        sweep_leftovers()
        self.tag = f"{os.getpid()}x{next(_serial)}"
        self.bridge = f"tb{self.tag}"
        self.hosts: list[Host] = []
        self._uts = uts_available()
        with _allocation_lock():
            self.subnet = f"{SUBNET}.{_free_subnet()}"
            ip("link", "add", self.bridge, "type", "bridge")
            try:
                ip("addr", "add", f"{self.subnet}.{BRIDGE_ADDRESS}/24", "dev", self.bridge)
                ip("link", "set", self.bridge, "up")
            except NetnsError:
                ip("link", "del", self.bridge, check=False)
                raise

    @property
    def address(self) -> str:
        """This process's address on the bridge."""
        return f"{self.subnet}.{BRIDGE_ADDRESS}"

    def host(self, name: str) -> Host:
        """A new host ``name`` (a lowercase letter or digits), the next address on the bridge."""
        if not re.fullmatch(r"[a-z0-9]{1,3}", name) or any(h.name == name for h in self.hosts):
            raise ValueError(f"host name {name!r}: 1-3 lowercase letters or digits, unique")
        pid, serial = self.tag.split("x")
        host = Host(
            name=name,
            ns=f"tfd-{pid}-{serial}-{name}",
            veth=f"tv{self.tag}{name}",
            address=f"{self.subnet}.{len(self.hosts) + 1}",
            hostname=f"host-{name}" if self._uts else None,
        )
        self.hosts.append(host)  # before it exists: close() removes what was made of it
        ip("netns", "add", host.ns)
        ip("link", "add", host.veth, "type", "veth", "peer", "name", "eth0", "netns", host.ns)
        ip("link", "set", host.veth, "master", self.bridge, "up")
        ip("-n", host.ns, "addr", "add", f"{host.address}/24", "dev", "eth0")
        ip("-n", host.ns, "link", "set", "eth0", "up")
        ip("-n", host.ns, "link", "set", "lo", "up")
        return host

    def close(self) -> list[str]:
        """Kill every process of every host, remove the namespaces, the links and the bridge;
        returns what went wrong (nothing is raised: this runs in finalizers)."""
        problems: list[str] = []
        for host in self.hosts:
            try:
                host.kill_all()
            except NetnsError as exc:
                problems.append(str(exc))
            for args in (("link", "del", host.veth), ("netns", "del", host.ns)):
                out = ip(*args, check=False)
                if out.returncode != 0 and "Cannot find" not in out.stderr:
                    problems.append(f"ip {' '.join(args)}: {out.stderr.strip()}")
        ip("link", "del", self.bridge, check=False)
        self.hosts.clear()
        return problems

    def __enter__(self) -> Network:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
