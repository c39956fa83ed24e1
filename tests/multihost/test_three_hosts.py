"""Three hosts, one run, TLS and passwords on: host A runs the router, the replay and the
learner (``tfd up --actors 0``), hosts B and C join with two actors each (``tfd join``).

One stack for both tests (the second goes on where the first left it): every actor delivers
and takes learned weights, ``tfd status`` from C shows every service with its host and address;
then B is cut off for 15 s (its actors step on, buffer, and deliver everything once the link is
back, each chunk stored exactly once, and take the newest weights), then the router's host A is
cut off for 15 s (every service finds its way back by itself), and no process is restarted.
"""

from __future__ import annotations

import math
import re
import signal
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import pytest

from bench.netns import Host, Network
from services.actor.spool import recover
from tests.multihost.cluster import (
    Cluster,
    Expectations,
    Supervised,
    actors_by_id,
    blind,
    learner,
    read_snapshot,
    report,
    reporting,
    trained,
    wait_for,
    watch,
)

pytestmark = pytest.mark.timeout(480)  # a module's stack starts within its first test

RUN = "mh-three"
ACTORS_PER_HOST = 2
STARTUP_S = 300  # everything trained from cold on a shared 2-core machine
CUT_S = 15.0
# The newest weights after the link is back, by the actors' own clocks (weights_applied_at:
# the namespaces share this machine's clock): 1.0-4.2 s in fifteen runs on a loaded 2-core box,
# once each actor asked once per catch-up and in its own dtype (the figures report it against
# the 5 s target; before those rules, up to 7.7 s); this bound, twice the target, leaves room
# for a slower box
CATCH_UP_S = 10.0
RECONNECT_S = 60.0
CHUNK_STEPS = 16  # actor.chunk_steps of the run (cluster.SMALL)
MAX_INFLIGHT = 1  # actor.max_inflight_chunks (default)
# The learner makes 1-3 updates/s on a shared 2-core machine beside four simulators: at the
# default ratio (4 sampled per inserted transition) the rate limiter would hold the actors back
# and 15 s of B's buffered chunks would take minutes to drain. One sampled per four inserted
# keeps the limiter in place (the learner waits for data) without throttling the actors.
LOOSE_LIMITER = ("replay.samples_per_insert=0.25",)


CAUGHT_UP = re.compile(
    r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) tfd\.actor INFO weights/latest answered "
    r"in [\d.]+ s \(ask \d+ of a catch-up\): v(\d+)$",
    re.MULTILINE,
)


def caught_up_at(log: str, since: float, version: int) -> float | None:
    """The wall-clock time of an actor's first logged catch-up answer at ``version`` or above
    after ``since``; None if there is none (it may have caught up by a publication)."""
    for m in CAUGHT_UP.finditer(log):
        at = time.mktime(time.strptime(m[1], "%Y-%m-%d %H:%M:%S")) + int(m[2]) / 1000
        if at >= since and int(m[3]) >= version:
            return at
    return None


@dataclass
class Stack:
    cluster: Cluster
    a: Host
    b: Host
    c: Host
    top: Supervised  # tfd up on A
    joined: dict[str, Supervised]  # tfd join on B and C
    started: float

    def all(self) -> dict[str, Supervised]:
        return {"a": self.top, **self.joined}

    def ids(self, host: str) -> set[int]:
        """The actor ids the host's actors run as (from their logs)."""
        return {p.actor for p in self.joined[host].actors()}


@pytest.fixture(scope="module")
def stack(network: Network, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("three")
    a, b, c = network.host("a"), network.host("b"), network.host("c")
    cluster = Cluster(tmp, RUN, a, LOOSE_LIMITER)
    started = time.monotonic()
    top = cluster.up(a, actors=0)
    joined = {h.name: cluster.join(h, ACTORS_PER_HOST) for h in (b, c)}
    try:
        yield Stack(cluster, a, b, c, top, joined, started)
    finally:
        cluster.close()


def wait_trained(stack: Stack) -> dict[str, Any]:
    total = ACTORS_PER_HOST * len(stack.joined)
    return wait_for(
        stack.cluster.status, lambda s: trained(s, total), STARTUP_S,
        f"the three hosts did not train with {total} actors delivering on learned weights",
    )  # fmt: skip


def test_three_hosts_train_and_a_third_host_sees_every_service(stack: Stack) -> None:
    cluster, expect = stack.cluster, Expectations()
    with reporting(cluster):
        wait_trained(stack)
        trained_s = time.monotonic() - stack.started
        seen = cluster.status_from(stack.c)  # tfd status --json, run on C
        ids = [a["id"] for a in seen["actors"]]
        assert len(ids) == 2 * ACTORS_PER_HOST == len(set(ids)), seen["actors"]
        assert {"replay", "learner"} <= set(seen), f"tfd status on C: {seen}"
        assert {"replay/0", "learner/0", *(f"actor/{i}" for i in ids)} <= set(seen["alive"])
        assert all(a["chunks_sent"] > 0 and a["weights_version"] >= 1 for a in seen["actors"])
        on = {name: stack.ids(name) for name in stack.joined}
        assert all(len(found) == ACTORS_PER_HOST for found in on.values()), on
        assert on["b"].isdisjoint(on["c"]) and on["b"] | on["c"] == set(ids), on
        hosts = {"b": stack.b, "c": stack.c}
        for actor in seen["actors"]:
            host = next(hosts[n] for n, found in on.items() if actor["id"] in found)
            assert actor["address"] == host.address, (actor["id"], actor["address"], host)
            if host.hostname is not None:
                assert actor["host"] == host.hostname, (actor["id"], actor["host"])
        for service in ("replay", "learner"):
            assert seen[service]["address"] == stack.a.address, seen[service]
            if stack.a.hostname is not None:
                assert seen[service]["host"] == stack.a.hostname, seen[service]
        for actor in seen["actors"]:  # delivered: seconds since the last acknowledgement
            since = actor.get("last_delivered_s")
            expect.check(
                isinstance(since, int | float) and math.isfinite(since) and since >= 0,
                f"actor {actor['id']} has delivered {actor['chunks_sent']} chunks, but its "
                f"status says last_delivered_s = {since!r} (buffered {actor['buffered']})",
            )
        report("three-hosts", {
            "trained_after_s": round(trained_s, 1), "actor_ids": on,
            "addresses": {a["id"]: a["address"] for a in seen["actors"]},
            "learner_updates": seen["learner"]["updates"],
            "weights_version": seen["learner"]["weights_version"],
        })  # fmt: skip
        expect.verify()


def test_a_cut_off_host_steps_on_and_delivers_everything_once_and_all_reconnect(
    stack: Stack,
) -> None:
    cluster, expect = stack.cluster, Expectations()
    figures: dict[str, Any] = {}
    with reporting(cluster):
        start = wait_trained(stack)
        pids = {name: s.pids() for name, s in stack.all().items()}
        ids_b, ids_c = stack.ids("b"), stack.ids("c")
        before = actors_by_id(start)

        # ---- B cut off: the rest trains on; B's actors step on and buffer
        stack.b.cut()
        cut_at = time.monotonic()
        during = watch(cluster, CUT_S)  # the partition's length, watched from this host
        figures["blind_during_b_cut_s"] = round(blind(during, cut_at), 2)
        trained_during = max(learner(s).get("updates", 0) for _, s in during)
        expect.check(
            trained_during > learner(start)["updates"],
            f"the learner was not seen training while B was cut off (updates "
            f"{learner(start)['updates']} -> {trained_during}; its status unreadable through "
            f"the router for {figures['blind_during_b_cut_s']} s of the {CUT_S:g} s)",
        )
        last = [*during, (time.monotonic(), cluster.status())]
        newest = max(learner(s).get("weights_version", -1) for _, s in last)
        with cluster.observing() as observer, ThreadPoolExecutor(1) as pool:
            stack.b.heal()
            healed_at, healed_wall = time.monotonic(), time.time()
            # when each applied what it held when first seen at v>=newest (a later version
            # would only make this later): an upper bound on the catch-up, by their clocks
            applying = pool.submit(cluster.applied, observer, ids_b, newest, RECONNECT_S)
            back = wait_for(
                cluster.status, lambda s: ids_b <= set(actors_by_id(s)), RECONNECT_S,
                "B's actors did not come back after the link did",
            )  # fmt: skip
            figures["b_back_after_heal_s"] = round(time.monotonic() - healed_at, 2)
            applied = applying.result()
        figures["b_weights_seen_after_heal_s"] = round(time.monotonic() - healed_at, 2)
        # a status reading can come seconds after the weights (a draining actor answers late),
        # so each actor's own log line of its catch-up's answer counts where it is earlier
        for i in ids_b:
            took = caught_up_at(stack.joined["b"].actor_log(i), healed_wall, newest)
            applied[i] = min(applied[i], took) if took is not None else applied[i]
        catch_up = max(max(applied.values()) - healed_wall, 0.0)  # 0: held through the cut
        figures["b_weights_catch_up_s"] = round(catch_up, 2)
        figures["b_weights_newest_at_heal"] = newest
        expect.check(
            catch_up <= CATCH_UP_S,
            f"B's actors took the newest weights (v{newest}) {catch_up:.1f} s after the link "
            f"came back: more than {CATCH_UP_S:g} s (the target is 5 s)",
        )
        after = actors_by_id(back)
        for i in ids_b:  # stepped through the cut: more than a blocked actor could have made
            stepped = after[i]["env_steps"] - before[i]["env_steps"]
            assert stepped > (MAX_INFLIGHT + 1) * CHUNK_STEPS, (i, before[i], after[i])
            assert after[i]["outage_s"] > before[i]["outage_s"], (i, after[i])
            figures[f"b_actor_{i}_steps_during_cut"] = stepped
            figures[f"b_actor_{i}_held_at_reconnect"] = after[i]["buffered"]
        drained = wait_for(
            cluster.status,
            lambda s: all(
                actors_by_id(s).get(i, {}).get("state") == "ok"
                and actors_by_id(s)[i]["buffered"] <= MAX_INFLIGHT
                for i in ids_b
            ),
            RECONNECT_S, "B's actors did not deliver what they buffered during the cut",
        )  # fmt: skip
        figures["b_drained_after_heal_s"] = round(time.monotonic() - healed_at, 2)
        for i in ids_b:
            figures[f"b_actor_{i}_chunks_acked_since_cut"] = (
                actors_by_id(drained)[i]["chunks_sent"] - before[i]["chunks_sent"]
            )
        for i in ids_b:
            log = stack.joined["b"].actor_log(i)
            held = [line for line in log.splitlines() if "replay not answering" in line]
            figures[f"b_actor_{i}_outage_log"] = held[-1].split(";")[-1].strip() if held else ""

        # ---- the router's host A cut off: every service reconnects by itself
        edge = wait_for(
            cluster.status, lambda s: "learner" in s and len(s["actors"]) == len(before),
            RECONNECT_S, "every service in the status before A's cut",
        )  # fmt: skip
        stack.a.cut()
        time.sleep(CUT_S)
        stack.a.heal()
        healed_at = time.monotonic()
        first = wait_for(
            cluster.status, lambda s: "learner" in s, RECONNECT_S, "A cannot be reached again"
        )
        figures["a_reachable_after_heal_s"] = round(time.monotonic() - healed_at, 2)
        was = actors_by_id(edge)
        back = wait_for(
            cluster.status,
            lambda s: learner(s).get("updates", 0) > learner(first)["updates"]
            and len(s["actors"]) == len(was)
            and all(
                actors_by_id(s).get(i, {}).get("chunks_sent", 0) > was[i]["chunks_sent"]
                for i in was
            ),
            RECONNECT_S,
            "after A's link came back, training did not go on with every actor delivering",
        )  # fmt: skip
        figures["a_all_delivering_after_heal_s"] = round(time.monotonic() - healed_at, 2)
        figures["learner_updates"] = [learner(start)["updates"], learner(back)["updates"]]
        assert {name: s.pids() for name, s in stack.all().items()} == pids, "a restart"

        # ---- a clean stop everywhere, then the accounting
        for name in ("b", "c"):
            stack.joined[name].proc.send_signal(signal.SIGTERM)
        for name in ("b", "c"):
            assert stack.joined[name].stopped() == 0, stack.joined[name].said()
        assert stack.top.stop() == 0, stack.top.said()
        assert "stopped: snapshot of" in stack.top.log("replay")
        figures |= account(stack, ids_b | ids_c)
        report("partition", figures)
        expect.verify()


def account(stack: Stack, ids: set[int]) -> dict[str, Any]:
    """Every actor process of B and C stopped cleanly; the replay holds each one's chunks
    0..k exactly once: those its final counters say were acknowledged, and any stored whose
    ack was lost (acks go with DROP) still in its spool, to be sent again at its next start;
    none were dropped."""
    snap = read_snapshot(stack.top.run_dir)
    procs = [p for s in stack.joined.values() for p in s.actors()]
    spools = {
        p.actor: recover(s.run_dir / f"{p.program}.spool")
        for s in stack.joined.values() for p in s.actors()
    }  # fmt: skip
    assert {p.actor for p in procs} == ids
    assert all(p.counters is not None for p in procs), "an actor printed no final counters"
    assert set(snap.stored) == {(p.actor, p.incarnation) for p in procs}, snap.stored
    out: dict[str, Any] = {}
    sent = duplicates = unacked = 0
    for p in procs:
        assert p.counters is not None
        stored = snap.stored[(p.actor, p.incarnation)]
        assert stored.contiguous, (p, stored)
        kept = [c for c in spools[p.actor] if c.seq < stored.high]  # stored, never acked
        # an actor counts a chunk once, at the first ack it receives: a resend after a lost ack
        # is answered "duplicate" and counted then
        assert p.counters["chunks_sent"] + len(kept) == stored.count, (p, stored, kept)
        unacked += sum(c.steps for c in kept)
        assert p.counters["dropped"] == 0, p
        sent += p.counters["transitions_sent"]
        duplicates += p.counters["duplicates"]
        out[f"actor_{p.actor}"] = {
            "stored_chunks": stored.count, "chunks_sent": p.counters["chunks_sent"],
            "duplicates": p.counters["duplicates"], "dropped": p.counters["dropped"],
            "resends": p.counters["resends"], "outage_s": round(p.counters["outage_s"], 1),
            "sessions_reopened": p.counters["sessions_reopened"], "stored_unacked": len(kept),
        }  # fmt: skip
    # no transition stored twice: what the actors were acknowledged for (and what is stored
    # but still spooled, its ack lost) is what was inserted
    assert sent + unacked == snap.inserted, (sent, unacked, snap.inserted)
    out["transitions"] = {
        "acked": sent, "stored_unacked": unacked, "inserted": snap.inserted,
        "duplicate_acks": duplicates,
    }  # fmt: skip
    return out
