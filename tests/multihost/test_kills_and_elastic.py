"""Kills and an elastic host, TLS and passwords on: host A runs the router, the replay and the
learner (``tfd up --actors 0``), host B joins with two actors (``tfd join``).

One stack for both tests (the second goes on where the first left it). First an actor, the
learner, the replay and the router are SIGKILLed in turn: supervisord starts each again,
training goes on within 30 s, no chunk acknowledged before a kill is lost, the learner's weights
versions go on above every version before and its update count from its last checkpoint's (one
with updates in it: the kill waits for it). Then host C joins with two actors and later leaves
(SIGTERM of its supervisord): the learner keeps updating through both, and the replay frees the
departed actors' streams after ``replay.stream_idle_s``. At the end everything stops cleanly and
the replay's snapshot is held against what the actors said they delivered.
"""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from bench.netns import Host, Network
from services.learner import checkpoint
from tests.multihost.cluster import (
    ActorProcess,
    Cluster,
    Expectations,
    Supervised,
    Watcher,
    actors_by_id,
    learner,
    longest_stall,
    read_snapshot,
    report,
    reporting,
    trained,
    wait_for,
)

pytestmark = pytest.mark.timeout(480)  # a module's stack starts within its first test

RUN = "mh-kills"
ACTORS_PER_HOST = 2
STARTUP_S = 300  # everything trained from cold on a shared 2-core machine
GOES_ON_S = 30.0  # training goes on after a kill within this
BACK_S = 120.0  # a killed process started again and serving (imports, a checkpoint, a log)
STREAM_IDLE_S = 3.0
CHECKPOINT_S = 5.0
SAMPLE_WAIT_S = 10.0  # network.timeout_s: the longest a sample request waits on the limiter
CHUNK_STEPS = 16
IDLE = re.compile(r"closed (\d+) streams idle for over")
SETTINGS = (
    # as in test_three_hosts: a learner this slow would hold the actors back at the default ratio
    "replay.samples_per_insert=0.25",
    f"replay.stream_idle_s={STREAM_IDLE_S:g}",
    f"learner.checkpoint_interval_s={CHECKPOINT_S:g}",
)


@dataclass
class Stack:
    cluster: Cluster
    a: Host
    b: Host
    c: Host
    top: Supervised  # tfd up on A
    b_join: Supervised
    started: float
    c_join: Supervised | None = None
    killed: dict[str, Any] = field(default_factory=dict)  # what test 1 noted for the accounting

    def actor_hosts(self) -> list[Supervised]:
        return [self.b_join, *([self.c_join] if self.c_join is not None else [])]


@pytest.fixture(scope="module")
def stack(network: Network, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("kills")
    a, b, c = network.host("a"), network.host("b"), network.host("c")
    cluster = Cluster(tmp, RUN, a, SETTINGS)
    started = time.monotonic()
    top = cluster.up(a, actors=0)
    b_join = cluster.join(b, ACTORS_PER_HOST)
    try:
        yield Stack(cluster, a, b, c, top, b_join, started)
    finally:
        cluster.close()


def wait_trained(stack: Stack, actors: int = ACTORS_PER_HOST) -> dict[str, Any]:
    return wait_for(
        stack.cluster.status, lambda s: trained(s, actors), STARTUP_S,
        f"the run did not train with {actors} actors delivering on learned weights",
    )  # fmt: skip


def sigkill(sup: Supervised, program: str) -> tuple[int, float]:
    """SIGKILL ``program``'s process; returns its pid and the time of the kill."""
    pid = sup.pids()[program]
    os.kill(pid, signal.SIGKILL)
    return pid, time.monotonic()


def restarted(sup: Supervised, program: str, old: int) -> int:
    """Until supervisord runs ``program`` again under a new pid; that pid."""
    pids = wait_for(
        sup.pids, lambda p: p.get(program, old) != old, BACK_S,
        f"supervisord on {sup.host.name} did not start {program} again",
    )  # fmt: skip
    return pids[program]


def saved_updates(path: Path) -> int:
    """The update count of the learner's checkpoint at ``path``; 0 while there is none (or,
    for a moment, while a new one is renamed into place)."""
    try:
        return int(checkpoint.read_info(path).counters["updates"])
    except (FileNotFoundError, checkpoint.CheckpointError):
        return 0


def complete(cluster: Cluster, ids: set[int]) -> dict[str, Any]:
    """A status with the replay, the learner and the actors ``ids`` in it."""
    return wait_for(
        cluster.status,
        lambda s: "replay" in s and "learner" in s and ids <= set(actors_by_id(s)),
        GOES_ON_S, f"a status with the replay, the learner and actors {sorted(ids)}",
    )  # fmt: skip


def goes_on(cluster: Cluster, base: dict[str, Any], actors: set[int], what: str) -> float:
    """Until the learner's update count passes ``base``'s and every actor in ``actors`` has
    delivered more than in ``base``; the seconds it took."""
    t0, was = time.monotonic(), actors_by_id(base)
    wait_for(
        cluster.status,
        lambda s: learner(s).get("updates", 0) > learner(base).get("updates", 0)
        and all(
            actors_by_id(s).get(i, {}).get("chunks_sent", 0) > was.get(i, {}).get("chunks_sent", 0)
            for i in actors
        ),
        GOES_ON_S + BACK_S,
        f"training did not go on after {what}",
    )  # fmt: skip
    return time.monotonic() - t0


def test_each_service_killed_in_turn_is_restarted_and_nothing_acknowledged_is_lost(
    stack: Stack,
) -> None:
    cluster, expect = stack.cluster, Expectations()
    figures: dict[str, Any] = {}
    with reporting(cluster):
        start = wait_trained(stack)
        figures["trained_after_s"] = round(time.monotonic() - stack.started, 1)
        pids = {"a": stack.top.pids(), "b": stack.b_join.pids()}
        ids = set(actors_by_id(start))
        highest = learner(start)["weights_version"]

        # ---- an actor (B's actor-0)
        victim = [p for p in stack.b_join.actors() if p.program == "actor-0"][-1]  # running
        before = complete(cluster, ids)
        acked = actors_by_id(before)[victim.actor]["chunks_sent"]
        old, killed_at = sigkill(stack.b_join, "actor-0")
        pids["b"]["actor-0"] = restarted(stack.b_join, "actor-0", old)
        goes_on(cluster, before, ids - {victim.actor}, "an actor's SIGKILL")
        total = time.monotonic() - killed_at
        expect.check(total <= GOES_ON_S, f"training went on {total:.1f} s after an actor's kill")
        figures["actor_kill"] = {"goes_on_s": round(total, 1)}

        def successor() -> ActorProcess | None:
            runs = [p for p in stack.b_join.actors() if p.program == "actor-0"]
            return runs[-1] if runs[-1].incarnation != victim.incarnation else None

        new = wait_for(successor, lambda p: p is not None, BACK_S, "no new actor-0 stepped")
        assert new is not None
        wait_for(
            cluster.status,
            lambda s: actors_by_id(s).get(new.actor, {}).get("incarnation") == new.incarnation
            and actors_by_id(s)[new.actor]["chunks_sent"] > 0,
            BACK_S, "the restarted actor did not deliver",
        )  # fmt: skip
        figures["actor_kill"] |= {
            "acked_before": acked, "delivering_again_s": round(time.monotonic() - killed_at, 1),
            "id": [victim.actor, new.actor],
        }  # fmt: skip
        stack.killed["actor"] = (victim, acked)

        # ---- the learner
        before = complete(cluster, ids)
        ln = learner(before)
        versions = [ln["weights_version"], *(a["weights_version"] for a in before["actors"])]
        highest = max(highest, *versions)
        saved_at = stack.top.run_dir / "checkpoint.safetensors"
        wait_for(  # a kill before the first checkpoint with updates would resume at update 0
            lambda: saved_updates(saved_at), lambda n: n > 0, 3 * CHECKPOINT_S + GOES_ON_S,
            "a checkpoint with updates in it",
        )  # fmt: skip
        old, killed_at = sigkill(stack.top, "learner")
        saved = checkpoint.read_info(saved_at).counters
        assert saved["updates"] > 0, saved
        pids["a"]["learner"] = restarted(stack.top, "learner", old)
        first = wait_for(
            cluster.status, lambda s: learner(s).get("weights_version", -1) > highest,
            BACK_S, f"the restarted learner did not publish above v{highest}",
        )  # fmt: skip
        back_s = time.monotonic() - killed_at
        assert learner(first)["updates"] >= saved["updates"], (learner(first), saved)
        goes_on(cluster, first, ids, "the learner's SIGKILL")
        wait_for(
            cluster.status,
            lambda s: all(a["weights_version"] > highest for a in s["actors"])
            and len(s["actors"]) == len(ids),
            GOES_ON_S, f"the actors did not take the new learner's weights (above v{highest})",
        )  # fmt: skip
        total = time.monotonic() - killed_at
        expect.check(total <= GOES_ON_S, f"training went on {total:.1f} s after the learner's kill")
        figures["learner_kill"] = {
            "updates_before": ln["updates"], "checkpoint_updates": saved["updates"],
            "updates_after": learner(first)["updates"], "version_before": highest,
            "updates_lost": ln["updates"] - saved["updates"],  # resumed at the checkpoint
            "version_after": learner(first)["weights_version"], "back_s": round(back_s, 1),
            "goes_on_s": round(total, 1),
        }  # fmt: skip

        # ---- the replay
        before = complete(cluster, ids)
        rp = before["replay"]
        old, killed_at = sigkill(stack.top, "replay")
        pids["a"]["replay"] = restarted(stack.top, "replay", old)
        first = wait_for(
            cluster.status, lambda s: "replay" in s, BACK_S, "the restarted replay did not answer"
        )
        assert first["replay"]["inserted"] >= rp["inserted"], (rp, first["replay"])
        assert first["replay"]["size"] >= rp["size"], (rp, first["replay"])
        goes_on(cluster, before, ids, "the replay's SIGKILL")
        total = time.monotonic() - killed_at
        expect.check(total <= GOES_ON_S, f"training went on {total:.1f} s after the replay's kill")
        figures["replay_kill"] = {
            "inserted_before": rp["inserted"], "goes_on_s": round(total, 1),
            "inserted_after_restore": first["replay"]["inserted"],
        }  # fmt: skip

        # ---- the router
        before = complete(cluster, ids)
        old, killed_at = sigkill(stack.top, "router")
        pids["a"]["router"] = restarted(stack.top, "router", old)
        goes_on(cluster, before, ids, "the router's SIGKILL")
        total = time.monotonic() - killed_at
        expect.check(total <= GOES_ON_S, f"training went on {total:.1f} s after the router's kill")
        figures["router_kill"] = {"goes_on_s": round(total, 1)}

        # nothing else was restarted
        assert {"a": stack.top.pids(), "b": stack.b_join.pids()} == pids, "another restart"
        report("kills", figures)
        expect.verify()


def test_a_host_joins_and_leaves_and_the_learner_never_stalls(stack: Stack) -> None:
    cluster, expect = stack.cluster, Expectations()
    figures: dict[str, Any] = {}
    with reporting(cluster):
        start = wait_trained(stack)
        ids_b = set(actors_by_id(start))
        watcher = Watcher(cluster)
        try:
            joined_at, join_log = time.monotonic(), len(stack.top.log("replay"))
            stack.c_join = cluster.join(stack.c, ACTORS_PER_HOST)
            both = wait_for(
                cluster.status, lambda s: trained(s, 2 * ACTORS_PER_HOST), BACK_S,
                "C's actors did not deliver on learned weights",
            )  # fmt: skip
            ids_c = set(actors_by_id(both)) - ids_b
            assert len(ids_c) == ACTORS_PER_HOST, (ids_b, actors_by_id(both))
            assert {p.actor for p in stack.c_join.actors()} == ids_c
            figures["c_delivering_after_join_s"] = round(time.monotonic() - joined_at, 1)
            figures["c_ids"] = ids_c
            # C runs a while, then leaves
            left_log = len(stack.top.log("replay"))
            left_at = time.monotonic()
            assert stack.c_join.stop() == 0, stack.c_join.said()
            figures["c_stopped_in_s"] = round(time.monotonic() - left_at, 1)
            wait_for(
                cluster.status,
                lambda s: "learner" in s
                and not any(f"actor/{i}" in s["alive"] for i in ids_c)
                and set(actors_by_id(s)) == ids_b,
                GOES_ON_S, "C's actors are still listed after it left",
            )  # fmt: skip
            figures["c_gone_from_status_s"] = round(time.monotonic() - left_at, 1)

            def closed(since: int) -> int:
                """Streams the replay closed as idle in its log from byte ``since`` on."""
                return sum(int(n) for n in IDLE.findall(stack.top.log("replay")[since:]))

            # each of C's streams (one per actor and robot) is closed after it left; B's go on
            c_streams = ACTORS_PER_HOST * cluster.observer.world.num_robots
            wait_for(
                lambda: (closed(left_log), closed(join_log)),
                lambda n: n[0] >= 1 and n[1] >= c_streams,
                STREAM_IDLE_S + 20, f"the replay did not close C's {c_streams} idle streams",
            )  # fmt: skip
            figures["closed_after_leave_s"] = round(time.monotonic() - left_at, 1)
            figures["streams_closed_since_join"] = closed(join_log)
            calm = wait_for(
                cluster.status,
                lambda s: learner(s).get("updates", 0) > learner(both)["updates"] + 5,
                GOES_ON_S, "the learner did not go on after C left",
            )  # fmt: skip
            until = time.monotonic()
        finally:
            series = watcher.stop()
        stall = longest_stall(series, joined_at, until)
        figures["learner_longest_stall_s"] = round(stall, 1)
        figures["learner_updates"] = [learner(start)["updates"], learner(calm)["updates"]]
        expect.check(
            stall <= SAMPLE_WAIT_S,
            f"the learner's updates stood still for {stall:.1f} s while C joined and left",
        )
        for p in stack.c_join.actors():  # left cleanly: delivered what it held
            assert p.counters is not None, p
            assert p.counters["dropped"] == 0, p
            assert "unacknowledged: kept in" not in stack.c_join.log(p.program), p

        # ---- a clean stop, then the accounting
        assert stack.b_join.stop() == 0, stack.b_join.said()
        assert stack.top.stop() == 0, stack.top.said()
        figures |= account(stack, ids_c)
        report("elastic", figures)
        expect.verify()


def account(stack: Stack, departed: set[int]) -> dict[str, Any]:
    """The replay's snapshot against the actors' final counters.

    Every incarnation's seqs are 0..k, each once. An actor process that stopped cleanly and
    followed no other in its program has as many stored as it was acknowledged for (an actor
    counts a chunk once, at its first ack). The one that followed the killed actor also resent
    what that one left in its spool, so its count lies between its own stored chunks and those
    plus its predecessor's. A killed actor prints no final counters: for it the last status read
    before the kill is all there is, and its incarnation must hold at least that many. None of
    the departed host's streams is open at the end."""
    snap = read_snapshot(stack.top.run_dir)
    runs = {
        (sup.host.name, prog): [p for p in sup.actors() if p.program == prog]
        for sup in stack.actor_hosts() for prog in sup.programs() if prog.startswith("actor")
    }  # fmt: skip
    procs = [p for found in runs.values() for p in found]
    out: dict[str, Any] = {"inserted": snap.inserted, "incarnations": len(snap.stored)}
    assert set(snap.stored) == {(p.actor, p.incarnation) for p in procs}, snap.stored
    for key, stored in snap.stored.items():
        assert stored.contiguous, (key, stored)
    victim, acked_seen = stack.killed.get("actor", (None, 0))
    for (host, prog), found in runs.items():
        for k, p in enumerate(found):
            stored = snap.stored[(p.actor, p.incarnation)]
            name = f"{host}/{prog}/{k}"
            if p.counters is None:  # killed: only the victim may be
                assert victim is not None and p.incarnation == victim.incarnation, p
                assert stored.count >= acked_seen, (p, stored, acked_seen)
                out[name] = {"id": p.actor, "killed": True, "acked_seen": acked_seen,
                             "stored": stored.count}  # fmt: skip
                continue
            assert p.counters["dropped"] == 0, p
            acked = p.counters["chunks_sent"]  # each chunk counted once, at its first ack
            before = sum(snap.stored[(q.actor, q.incarnation)].count for q in found[:k])
            if k == 0:
                assert acked == stored.count, (p, stored)
            else:  # its own, and what it resent of those before it
                assert stored.count <= acked <= stored.count + before, (p, stored, before)
            out[name] = {
                "id": p.actor, "stored": stored.count, "chunks_sent": p.counters["chunks_sent"],
                "duplicates": p.counters["duplicates"], "resends": p.counters["resends"],
            }  # fmt: skip
    gone = [k for k in snap.streams if k[0] in departed]
    assert not gone, f"streams of the departed actors still open: {gone}"
    out["open_streams_at_stop"] = len(snap.streams)
    return out
