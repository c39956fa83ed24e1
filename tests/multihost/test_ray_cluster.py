"""A run on a real three-node Ray cluster (:mod:`bench.raynodes`: ``ray start`` in three
network namespaces, each with its own PID namespace; token auth on), through ``tfd ray``.

One cluster and one ``tfd ray up`` for the whole scenario, step by step: two actors train
(the replay fills, the learner updates, every actor on learned weights), one on each worker
node; nothing listens beyond the ports docs/operations.md names; ``tfd ray scale`` to three
adds an actor with a fresh id; ``ray stop --force`` on one worker node has its actors started
again on the other and training goes on; ``tfd ray down`` stops everything within 30 s, with no
service process left on any node; and the replay holds every transition the actors were
acknowledged for, each once (the multi-host tests' accounting).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from bench.harness import tfd_argv
from bench.netns import Network
from bench.raynodes import PORTS, WORKER_PORTS, RayNode
from common import config as cfgmod
from services.actor.spool import recover
from services.up import status
from tests.multihost.cluster import (
    SMALL,
    ActorProcess,
    actor_processes,
    actors_by_id,
    learner,
    read_snapshot,
    report,
    sets,
    trained,
    wait_for,
)

pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
pytestmark = [pytest.mark.cluster, pytest.mark.timeout(600)]

RUN = "ray-three"
ROUTER_PORT = 7447
STARTUP_S = 300.0  # three Ray nodes and a run trained from cold on a shared 2-core machine
STEP_S = 180.0
DOWN_S = 30.0
# Ray CPUs: the head holds the replay and the learner (1 each) and nothing more; each worker
# room for three actors, so one worker can take the other's after a hard stop
HEAD_CPUS, WORKER_CPUS = 2, 3
SETTINGS = (
    *SMALL, "replay.samples_per_insert=0.25", "ray.actor_cpus=1", "ray.learner_cpus=1",
    "ray.replay_cpus=1", "actor.overlap=off",
)  # fmt: skip


@dataclass
class RayRun:
    head: RayNode
    workers: dict[str, RayNode]  # by host name
    tmp: Path
    observer: cfgmod.Config

    @property
    def run_dir(self) -> Path:
        return self.tmp / "runs" / RUN

    def tfd(self, *args: str) -> dict[str, Any]:
        """``tfd ray ARGS --json`` on the head node; its JSON."""
        done = self.head.run(
            tfd_argv("ray", *args, "--address", f"{self.head.host.address}:6379",
                     "--node-ip-address", self.head.host.address, "--json"),
        )  # fmt: skip
        assert done.returncode == 0, f"tfd ray {args[0]}: {done.stderr[-3000:]}"
        result: dict[str, Any] = json.loads(done.stdout)
        return result

    def status(self) -> dict[str, Any]:
        try:
            return status(self.observer, timeout_s=2.0)
        except Exception as exc:  # the router restarting, or not up yet
            return {"run": RUN, "alive": [], "actors": [], "error": str(exc)}

    def logs(self) -> str:
        parts = [f"=== ray {n.host.name}\n{n.said()[-2000:]}" for n in self.nodes()]
        for log in sorted((self.run_dir / "logs").glob("*.log")):
            parts.append(f"--- {log.name}\n{log.read_text(errors='replace')[-2500:]}")
        return "\n".join(parts)

    def nodes(self) -> list[RayNode]:
        return [self.head, *self.workers.values()]

    def actors(self) -> dict[str, list[ActorProcess]]:
        """Every actor process of the run, by program (``actor-K``), from the shared logs."""
        logs = sorted((self.run_dir / "logs").glob("actor-*.log"))
        return {p.stem: actor_processes(p.stem, p.read_text(errors="replace")) for p in logs}


@pytest.fixture(scope="module")
def ray_run(network: Network, tmp_path_factory: pytest.TempPathFactory) -> Iterator[RayRun]:
    tmp = tmp_path_factory.mktemp("ray")
    head = RayNode.start(network.host("h"), tmp, None, HEAD_CPUS)
    wait_for(head.nodes_alive, lambda n: n == 1, 120, "the Ray head did not start", 1.0)
    workers = {n: RayNode.start(network.host(n), tmp, head, WORKER_CPUS) for n in ("w1", "w2")}
    wait_for(head.nodes_alive, lambda n: n == 3, 120, "the workers did not join", 1.0)
    auth = tmp / "auth"
    made = subprocess.run(
        tfd_argv("auth", "init", str(auth), "--host", head.host.address),
        capture_output=True, text=True, check=False, timeout=120,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    observer = cfgmod.load("smoke", None, [
        *SETTINGS, f"run.name={RUN}", f"network.auth_dir={auth}", "network.timeout_s=3",
        f"network.connect=tls/{head.host.address}:{ROUTER_PORT}",
    ])  # fmt: skip
    try:
        yield RayRun(head, workers, tmp, observer)
    finally:
        for node in (head, *workers.values()):
            node.remove()


def listeners(node: RayNode) -> list[tuple[str, int, str]]:
    """What listens for TCP in the node: (address, port, the process's command line)."""
    shown = node.host.run(["ss", "-ltnpH"]).stdout
    out: list[tuple[str, int, str]] = []
    for line in shown.splitlines():
        fields = line.split()
        address, _, port = fields[3].rpartition(":")
        pid = line.split("pid=", 1)[1].split(",", 1)[0] if "pid=" in line else ""
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(
            errors="replace") if pid and Path(f"/proc/{pid}").exists() else ""  # fmt: skip
        out.append((address, int(port), cmd))
    return out


def check_listeners(run: RayRun) -> dict[str, list[int]]:
    """Ray listens only on the ports named (:data:`bench.raynodes.PORTS`, the workers' range),
    the dashboard's HTTP port not at all; of tfd's services only the router listens, on the
    head's address alone."""
    seen: dict[str, list[int]] = {}
    for node in run.nodes():
        ports = []
        for address, port, cmd in listeners(node):
            ports.append(port)
            if "services.cli" in cmd:
                assert "router" in cmd.split() and port == ROUTER_PORT, (node.host.name, cmd)
                assert address == node.host.address == run.head.host.address, (address, cmd)
                continue
            assert port in PORTS or port in WORKER_PORTS, (node.host.name, address, port, cmd)
        assert 8265 not in ports, f"the dashboard listens on {node.host.name}"
        seen[node.host.name] = sorted(set(ports))
    return seen


def actor_hosts(s: dict[str, Any]) -> dict[int, str]:
    return {int(a["id"]): str(a.get("address")) for a in s.get("actors", [])}


def test_ray_cluster_trains_scales_survives_a_lost_node_and_stops(ray_run: RayRun) -> None:
    run, figures = ray_run, dict[str, Any]()
    try:
        first = up_and_train(run, figures)
        scale_to_three(run, first)
        third = learner_killed(run)
        lost, acked_before = w1_stopped_hard(run, third, figures)
        down(run, figures)
        figures |= account(run, lost, acked_before)
        report("ray-cluster", figures)
    except BaseException:
        print(run.logs())
        raise


def up_and_train(run: RayRun, figures: dict[str, Any]) -> dict[str, Any]:
    """``tfd ray up --actors 2``: router, replay and learner on the head, one actor on each
    worker, training; nothing listens beyond the ports named."""
    started = time.monotonic()
    up = run.tfd("up", "--run", RUN, "--actors", "2", "--preset", "smoke",
                 *sets([*SETTINGS, f"run.root_dir={run.tmp / 'runs'}",
                        f"network.auth_dir={run.tmp / 'auth'}"]))  # fmt: skip
    assert up["endpoint"] == f"tls/{run.head.host.address}:{ROUTER_PORT}", up
    where = up["services"]
    on_head = {where[s]["node_ip"] for s in ("router", "replay", "learner")}
    assert on_head == {run.head.host.address}, where
    first = wait_for(run.status, lambda s: trained(s, 2), STARTUP_S, "2 actors trained", 1.0)
    figures["trained_after_s"] = round(time.monotonic() - started, 1)
    workers = sorted(w.host.address for w in run.workers.values())
    assert sorted(actor_hosts(first).values()) == workers, first["actors"]
    assert first["replay"]["size"] > 0 and learner(first)["updates"] > 0
    figures["listening"] = check_listeners(run)
    wrong = {**run.head.env, "RAY_AUTH_TOKEN": "0" * 64}
    wrong.pop("RAY_AUTH_TOKEN_PATH")
    refused = run.head.run([str(Path(sys.executable).parent / "ray"), "status"], 60, wrong)
    assert refused.returncode != 0, f"a wrong Ray token was let in: {refused.stdout[-500:]}"
    return first


def scale_to_three(run: RayRun, first: dict[str, Any]) -> dict[str, Any]:
    """``tfd ray scale --actors 3``: one more actor, with a fresh id, training."""
    old = set(actors_by_id(first))
    run.tfd("scale", "--run", RUN, "--actors", "3")
    third = wait_for(run.status, lambda s: trained(s, 3), STEP_S, "3 actors trained", 1.0)
    fresh = set(actors_by_id(third)) - old
    assert len(fresh) == 1 and fresh.isdisjoint(old), (old, actors_by_id(third))
    return third


def learner_killed(run: RayRun) -> dict[str, Any]:
    """The learner's process SIGKILLed: its Ray actor dies with it, Ray starts both again.
    Before that: it blocks no signal (its Ray worker's main thread blocks SIGINT)."""
    pid = _pid_of(run, "learner")
    status = Path(f"/proc/{pid}/status").read_text()
    assert int(status.split("SigBlk:")[1].split()[0], 16) == 0, status
    os.kill(pid, signal.SIGKILL)
    log = run.run_dir / "logs" / "learner.log"
    wait_for(log.read_text, lambda t: "learner starting again" in t, STEP_S,
             "Ray did not start the killed learner again", 1.0)  # fmt: skip
    after = wait_for(run.status, lambda s: trained(s, 3), STEP_S, "no training after it")
    assert _pid_of(run, "learner") != pid
    return after


def w1_stopped_hard(
    run: RayRun, third: dict[str, Any], figures: dict[str, Any]
) -> tuple[set[int], dict[int, int]]:
    """``ray stop --force`` on w1: no service left there, its actors start again on w2 and
    training goes on. The actors lost, and what each had been acknowledged for before."""
    w1, w2 = run.workers["w1"].host.address, run.workers["w2"].host.address
    lost = {i for i, address in actor_hosts(third).items() if address == w1}
    assert lost, f"no actor on w1: {actor_hosts(third)}"
    acked_before = {int(a["id"]): int(a["chunks_sent"]) for a in third["actors"]}
    stopped = run.workers["w1"].stop_hard()
    # -9: it ended `ray start --block` too, the node's first process, and the kernel then
    # ended everything in its PID namespace, `ray stop` with it
    assert stopped.returncode in (0, -9), stopped.stderr
    run.workers["w1"].proc.wait(timeout=30)
    wait_for(run.workers["w1"].host.pids,
             lambda p: not any("services.cli" in _cmdline(pid) for pid in p),
             30, "a service outlived w1's Ray")  # fmt: skip
    updates = learner(third)["updates"]
    back = wait_for(
        run.status,
        lambda s: trained(s, 3) and set(actor_hosts(s).values()) == {w2}
        and learner(s).get("updates", 0) > updates
        and all(a["chunks_sent"] > 0 for a in s["actors"] if int(a["id"]) in lost),
        STEP_S, "w1's actors did not start again on w2 and train",
    )  # fmt: skip
    figures["lost_actors"] = sorted(lost)
    figures["after_loss"] = actor_hosts(back)
    return lost, acked_before


def down(run: RayRun, figures: dict[str, Any]) -> None:
    """``tfd ray down``: every service stops within 30 s, none is left on any node, the
    replay wrote its snapshot."""
    t0 = time.monotonic()
    stopped = run.tfd("down", "--run", RUN)
    figures["down_s"] = round(time.monotonic() - t0, 1)
    assert figures["down_s"] <= DOWN_S, figures
    assert stopped["replay"] == 0 and stopped["learner"] == 0, stopped
    for node in run.nodes():
        left = [pid for pid in node.host.pids() if "services.cli" in _cmdline(pid)]
        assert not left, f"{node.host.name}: {[_cmdline(p) for p in left]}"
    assert "stopped: snapshot of" in (run.run_dir / "logs" / "replay.log").read_text()


def _pid_of(run: RayRun, service: str) -> int:
    """The pid of ``service``'s process (``tfd <service>`` under its owner) on the head."""
    for pid in run.head.host.pids():
        argv = _cmdline(pid).split()
        if "services.cli" in argv and service in argv:
            return pid
    raise AssertionError(f"no {service} process on the head")


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def account(run: RayRun, lost: set[int], acked_before: dict[int, int]) -> dict[str, Any]:
    """The replay's snapshot against the actors' counters, as tests/multihost count: each
    incarnation's seqs are 0..k, each once; an actor process that stopped cleanly was
    acknowledged for what is stored of it, less what its spool still holds (stored, the ack
    lost), plus what it resent of a killed predecessor of its slot; a killed one (on w1) has at
    least what its last status said was acknowledged."""
    snap = read_snapshot(run.run_dir)
    programs = run.actors()
    procs = [p for found in programs.values() for p in found]
    assert set(snap.stored) == {(p.actor, p.incarnation) for p in procs}, snap.stored
    out: dict[str, Any] = {"inserted": snap.inserted, "incarnations": len(snap.stored)}
    acked_total = 0
    for program, found in programs.items():
        spool = recover(run.run_dir / f"actor-slot-{program.removeprefix('actor-')}.spool")
        for k, p in enumerate(found):
            stored = snap.stored[(p.actor, p.incarnation)]
            assert stored.contiguous, (p, stored)
            if p.counters is None:  # killed with w1
                assert p.actor in lost and stored.count >= acked_before.get(p.actor, 0), p
                continue
            assert p.counters["dropped"] == 0, p
            kept = [c for c in spool if c.seq < stored.high] if k == len(found) - 1 else []
            before = sum(snap.stored[(q.actor, q.incarnation)].count for q in found[:k])
            acked = p.counters["chunks_sent"] + len(kept)
            if k == 0:
                assert acked == stored.count, (p, stored, kept)
            else:  # its own, and what it resent of those before it on its slot
                assert stored.count <= acked <= stored.count + before, (p, stored, before, kept)
            acked_total += p.counters["transitions_sent"]
            out[f"{program}/{k}"] = {"id": p.actor, "stored": stored.count, "acked": acked}
    out["acked_transitions"] = acked_total
    return out


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-s"]))
