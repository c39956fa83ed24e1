"""The actor service against the real replay service on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from bench import harness
from bench.harness import free_port, query_status
from common.bus import ReplayClient, WeightsOut, session_config
from common.config import ExplorationConfig, NetworkConfig
from common.config import load as load_config
from common.model import build_network, weights_to_bytes
from common.run_record import RunPaths
from common.wire import ActorStatus, Chunk, EpisodeEnd, Keys, Weights, decode, encode
from services.actor.node import ActorNode
from services.actor.run_steps import RunSteps
from services.actor.spool import recover
from services.replay import snapshot
from services.replay.log import LogReader
from tests.test_replay_service import RUN, Service, wait_alive
from tests.test_replay_service import chunk as made_chunk

# no learner samples: once 20 are stored the limiter admits 2000 / 8 = 250 more, then holds
HOLDING = (
    "--set", "replay.samples_per_insert=8", "--set", "replay.rate_error_buffer=2000",
    "--set", "replay.capacity_transitions=5000",
)  # fmt: skip


def test_the_global_step_adds_the_actors_own_steps_to_the_replays_last_count() -> None:
    """2 robots: 2,000 transitions at the replay are 1,000 env steps; this actor's 10 steps
    since then are added; epsilon (linear, 1.0 -> 0.0 over 2,000 steps) follows."""
    exploration = ExplorationConfig(epsilon_start=1.0, epsilon_end=0.0, epsilon_decay_steps=2000)
    steps = RunSteps(exploration, robots=2, actor=0, actors=4)
    assert steps.global_step(env_steps=50) == 50  # no stats yet: its own steps alone
    steps.on_replay_inserted(2000, env_steps=300)
    assert steps.global_step(env_steps=310) == 1010
    assert steps.epsilon(env_steps=300) == pytest.approx(0.5)


def actor_args(port: int, root: Path, steps: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "services.cli", "actor", "--id", "3", "--steps", str(steps),
        "--preset", "smoke", "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
        "--set", f"network.connect=tcp/127.0.0.1:{port}", "--set", "network.timeout_s=2",
        "--set", "actor.chunk_steps=16", "--set", "actor.retry_s=0.2",
        "--set", "actor.drain_s=60", *extra,
    ]  # fmt: skip


def test_an_actor_buffers_while_the_replay_is_down_reopens_its_session_then_delivers_all(
    tmp_path: Path,
) -> None:
    """Inserts unanswered for 3 x network.timeout_s: the actor reopens its Zenoh session (what
    mends a session the router no longer routes to) and steps on; once the replay is up it
    delivers every chunk, none twice."""
    port = free_port()  # the router's: the actor, and later the replay, are its clients
    router = subprocess.Popen(
        harness.tfd_argv("router", "--set", f"network.listen=tcp/127.0.0.1:{port}"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 150), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    lines: list[bytes] = []
    assert actor.stderr is not None and actor.stdout is not None
    stderr = actor.stderr
    reader = threading.Thread(target=lambda: lines.extend(iter(stderr.readline, b"")))
    reader.start()
    deadline = time.monotonic() + 120  # the actor steps (and buffers) with no replay to talk to
    for awaited in (b"replay not answering", b"through the open Zenoh session: reopening it"):
        while not any(awaited in line for line in lines):
            assert time.monotonic() < deadline and actor.poll() is None, b"".join(lines).decode()
            time.sleep(0.2)
    service = Service(tmp_path, port)
    service.start("--set", "network.mode=client", "--set", f"network.connect=tcp/127.0.0.1:{port}")
    try:
        actor.wait(timeout=180)
        out = actor.stdout.read()
        reader.join(timeout=10)
        err = b"".join(lines)
        assert actor.returncode == 0, err.decode()
        counters = json.loads(out.decode().strip().splitlines()[-1])
        assert counters["env_steps"] == 150 and counters["resends"] > 0
        assert counters["sessions_reopened"] >= 1
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            status = ReplayClient(s, Keys(RUN)).status()
        # every transition the actor had acknowledged is stored, and none twice
        assert status.inserted == counters["transitions_sent"] > 0
        assert status.size == counters["transitions_sent"]
    finally:
        if actor.poll() is None:
            actor.kill()
        service.stop()
        harness.stop(router)
        print(service.log.read_text(errors="replace"))


def test_an_actor_applies_weights_and_refuses_another_variant(tmp_path: Path) -> None:
    port = free_port()
    service = Service(tmp_path, port)
    service.start()
    actor = subprocess.Popen(  # a float32 policy: it takes the float32 key this test puts on
        actor_args(port, tmp_path, 100000, "--set", "actor.precision=fp32"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            keys = Keys(RUN)
            pub = s.declare_publisher(keys.weights)

            def actor_status() -> ActorStatus | None:
                for r in s.get(keys.status("actor", 3), timeout=2):
                    if r.ok is not None:
                        return decode(r.ok.payload.to_bytes(), ActorStatus)
                return None

            deadline = time.monotonic() + 60
            while actor_status() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            right = Weights(7, 70, "tfdueling", weights_to_bytes(build_network("tfdueling")))
            wrong = Weights(9, 90, "tdueling", weights_to_bytes(build_network("tdueling")))
            version = -1.0
            while time.monotonic() < deadline and version != 7:
                pub.put(encode(right))
                time.sleep(0.5)
                status = actor_status()
                version = status.weights_version if status else -1
            assert version == 7
            pub.put(encode(wrong))  # newer, but of another variant: refused, v7 stays
            time.sleep(2)
            status = actor_status()
            assert status is not None and status.weights_version == 7
            assert status.env_steps > 0 and status.rejected == {"weights": 1}
        actor.terminate()
        _, err = actor.communicate(timeout=60)
        assert actor.returncode == 0
        assert b"on weights: weights v9: variant 'tdueling', this actor runs 'tfdueling'" in err
    finally:
        if actor.poll() is None:
            actor.kill()
        service.stop()
    assert np.isfinite(version)


@pytest.mark.parametrize("held", [False, True], ids=["stepping", "held-back"])
def test_an_actor_asks_for_the_newest_weights_as_soon_as_a_learner_token_appears(
    tmp_path: Path, held: bool
) -> None:
    """What makes a healed partition's actors catch up: the learner's token, seen again, has
    the actor ask weights/latest at once, not at its next 10 s refresh (WEIGHTS_REFRESH_S), and
    ask again a second later when that ask got nothing (a reply dropped under congestion);
    also while its step loop waits on back-pressure, as it does draining after a heal."""
    port = free_port()
    service = Service(tmp_path, port)
    service.start(*(HOLDING if held else ()))
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 100000), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    asked: list[float] = []
    weights = encode(Weights(5, 50, "tfdueling", weights_to_bytes(build_network("tfdueling"))))
    keys = Keys(RUN)

    def on_latest(query: zenoh.Query) -> None:  # no learner yet: the first asks go unanswered
        asked.append(time.monotonic())
        with query:
            if token is not None and len(asked) > before + 1:  # and the first after the token
                query.reply(keys.weights_latest, weights)

    token: zenoh.LivelinessToken | None = None
    before = 10**9
    try:
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            latest = s.declare_queryable(keys.weights_latest, on_latest)
            deadline = time.monotonic() + 60
            while not asked:  # the actor's ask at start, then nothing for 10 s
                assert time.monotonic() < deadline and actor.poll() is None
                time.sleep(0.05)
            time.sleep(1.0)
            while held:  # until the replay's limiter holds its step loop in the outbox's put
                assert time.monotonic() < deadline and actor.poll() is None
                status = query_status(s, keys.status("actor", 3), ActorStatus)
                if status is not None and status.state == "throttled":
                    break
            before = len(asked)
            token = s.liveliness().declare_token(keys.alive("learner", 0))
            appeared = time.monotonic()
            while len(asked) == before and time.monotonic() < appeared + 15:
                time.sleep(0.05)
            assert len(asked) > before, "the actor never asked again"
            waited = asked[before] - appeared
            assert waited < 3.0, f"asked {waited:.1f} s after the learner's token appeared"
            version, until = -1, time.monotonic() + 10
            while version != 5 and time.monotonic() < until:
                status = query_status(s, keys.status("actor", 3), ActorStatus)
                version = status.weights_version if status else -1
            assert version == 5, "the weights of the second answer were not applied"
            assert len(asked) >= before + 2
            again = asked[before + 1] - asked[before]
            assert again < 3.0, f"asked again {again:.1f} s after an unanswered ask"
            if held:
                status = query_status(s, keys.status("actor", 3), ActorStatus)
                assert status is not None and status.state == "throttled", status
            del latest
        actor.terminate()
        _, err = actor.communicate(timeout=60)
        assert actor.returncode == 0, err.decode()
    finally:
        if actor.poll() is None:
            actor.kill()
        service.stop()


def test_an_insert_sent_into_silence_is_sent_again_as_soon_as_the_replay_token_appears(
    tmp_path: Path,
) -> None:
    """A healed partition: the replay's token, seen again, ends the insert in flight (sent into
    the cut, its reply never coming) so the chunk goes again at once, not at its timeout."""
    port = free_port()
    router = subprocess.Popen(
        harness.tfd_argv("router", "--set", f"network.listen=tcp/127.0.0.1:{port}"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    argv = actor_args(port, tmp_path, 100000, "--set", "network.timeout_s=30")
    actor = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    asked: list[float] = []
    held: list[zenoh.Query] = []  # queries kept unanswered: what a cut link looks like

    def on_insert(query: zenoh.Query) -> None:
        asked.append(time.monotonic())
        held.append(query)

    try:
        conf = session_config(NetworkConfig(mode="client", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            keys = Keys(RUN)
            insert = s.declare_queryable(keys.insert, on_insert)
            deadline = time.monotonic() + 60
            while not asked:
                assert time.monotonic() < deadline and actor.poll() is None
                time.sleep(0.05)
            time.sleep(1.0)
            assert len(asked) == 1, "the first insert went again before its 30 s timeout"
            token = s.liveliness().declare_token(keys.alive("replay", 0))
            appeared = time.monotonic()
            while len(asked) == 1 and time.monotonic() < appeared + 40:
                time.sleep(0.05)
            assert len(asked) > 1, "the insert was never sent again"
            waited = asked[1] - appeared
            assert waited < 3.0, f"sent again {waited:.1f} s after the replay's token appeared"
            del insert, token
            held.clear()
        actor.kill()  # nothing to deliver to: no clean stop to wait for
        actor.wait(timeout=30)
    finally:
        if actor.poll() is None:
            actor.kill()
        harness.stop(router)


def test_under_back_pressure_an_actor_waits_for_the_limiter_and_a_clean_stop_loses_nothing(
    tmp_path: Path,
) -> None:
    port = free_port()
    service = Service(tmp_path, port)
    # no learner samples: once 20 are stored the limiter admits 2000 / 8 = 250 more, then holds
    service.start(*HOLDING)
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 100000, "--set", "actor.max_inflight_chunks=2"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            key = Keys(RUN).status("actor", 3)
            deadline = time.monotonic() + 120
            status = None
            while time.monotonic() < deadline:
                status = query_status(s, key, ActorStatus)
                if status is not None and status.state == "throttled" and status.waited_s > 3:
                    break
                time.sleep(0.5)
            assert status is not None and status.state == "throttled", status
            steps_then = status.env_steps
            time.sleep(3)
            held = query_status(s, key, ActorStatus)
            assert held is not None
            # the step loop waits for the limiter: a chunk or two of steps, not a backlog
            assert held.env_steps - steps_then <= 3 * 16 and held.buffered <= 2
            assert held.resends == 0 and held.outage_s == 0 and held.throttled_s > 0
            replay = ReplayClient(s, Keys(RUN)).status()
            assert replay.inserted <= 20 + 250 + 16 and replay.duplicates == 0
        actor.terminate()  # a clean stop: the last chunks go as final, past the limiter
        out, err = actor.communicate(timeout=90)
        assert actor.returncode == 0, err.decode()
        counters = json.loads(out.decode().strip().splitlines()[-1])
        assert b"unacknowledged" not in err and b"replay not answering" not in err
        with zenoh.open(conf) as s:
            after = ReplayClient(s, Keys(RUN)).status()
        built = counters["env_steps"]  # one robot: every step is a transition of some chunk
        assert after.inserted == counters["transitions_sent"] and after.duplicates == 0
        assert built - after.inserted < 16, "at most the chunk being built is not delivered"
    finally:
        if actor.poll() is None:
            actor.kill()
        service.stop()
        print(service.log.read_text(errors="replace"))


def test_a_killed_actor_sends_what_it_had_spooled_on_its_next_start(tmp_path: Path) -> None:
    port = free_port()
    service = Service(tmp_path, port)
    # no learner: once 20 are stored the limiter admits 250 more and then holds the actor back
    service.start(*HOLDING)
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 100000), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            key = Keys(RUN).status("actor", 3)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                status = query_status(s, key, ActorStatus)
                if status is not None and status.state == "throttled" and status.buffered > 0:
                    break
                time.sleep(0.5)
            actor.kill()  # SIGKILL: no drain, no goodbye
            actor.wait(timeout=30)
            before = ReplayClient(s, Keys(RUN)).status().inserted
        spool = tmp_path / RUN / "actor-3.spool"
        pending = recover(spool)
        assert pending, "the chunks in flight were spooled before they were sent"
        service.stop()
        # the learner caught up: the limiter lets everything in
        service.start(
            "--set", "replay.capacity_transitions=5000", "--set", "replay.samples_per_insert=-1"
        )  # fmt: skip
        again = subprocess.run(
            actor_args(port, tmp_path, 1), capture_output=True, timeout=120, check=False
        )
        assert again.returncode == 0, again.stderr.decode()
        assert f"{len(pending)} chunks an earlier run left undelivered".encode() in again.stderr
        counters = json.loads(again.stdout.decode().strip().splitlines()[-1])
        with zenoh.open(conf) as s:
            wait_alive(s)
            after = ReplayClient(s, Keys(RUN)).status()
        assert counters["transitions_sent"] >= sum(c.steps for c in pending)
        assert after.inserted == before + counters["transitions_sent"]
        assert after.duplicates == 0 and recover(spool) == []
    finally:
        if actor.poll() is None:
            actor.kill()
        service.stop()
        print(service.log.read_text(errors="replace"))


def test_an_actor_run_twice_against_one_replay_has_every_chunk_of_both_stored(
    tmp_path: Path,
) -> None:
    """Each run names its chunks by its own random incarnation, seqs from 0: no clock decides
    what is a duplicate, so a restart (whatever its clock says) loses nothing."""
    port = free_port()
    service = Service(tmp_path, port)
    service.start()
    try:
        runs = []
        for _ in range(2):
            done = subprocess.run(
                actor_args(port, tmp_path, 40), capture_output=True, timeout=180, check=False
            )
            assert done.returncode == 0, done.stderr.decode()
            runs.append(json.loads(done.stdout.decode().strip().splitlines()[-1]))
        with zenoh.open(
            session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        ) as s:
            wait_alive(s)
            status = ReplayClient(s, Keys(RUN)).status()
        for run in runs:  # all but the chunk being cut at the end went, and none was turned away
            assert run["transitions_sent"] > 40 - 16
            assert (run["duplicates"], run["refused"], run["stale"], run["dropped"]) == (0, 0, 0, 0)
        assert status.inserted == status.size == sum(run["transitions_sent"] for run in runs)
        assert status.duplicates == 0 and status.refused_by_reason == {}
        assert service.stop() == 0
        seen = snapshot.read(tmp_path / RUN / "replay.snap").store.state().seen
        # both runs counted their seqs from 0 (the same numbers), each under its own incarnation
        assert [(actor, floor, high) for actor, _, floor, high, _ in seen] == [
            (3, 0, run["chunks_sent"]) for run in runs
        ]
        assert len({incarnation for _, incarnation, *_ in seen}) == 2
    finally:
        if service.proc is not None and service.proc.poll() is None:
            service.stop()
        print(service.log.read_text(errors="replace"))


def test_a_second_actor_under_a_live_id_exits_2_at_start_or_once_the_replay_refuses_it(
    tmp_path: Path,
) -> None:
    port = free_port()
    service = Service(tmp_path, port)
    service.start()
    first_log = tmp_path / "first-actor.log"
    with open(first_log, "wb") as log:
        first = subprocess.Popen(
            actor_args(port, tmp_path, 100000), stdout=subprocess.DEVNULL, stderr=log
        )
    try:
        with zenoh.open(
            session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        ) as s:
            harness.wait_alive(s, Keys(RUN).alive("actor", 3), timeout_s=120)
            twin = subprocess.run(
                actor_args(port, tmp_path, 10), capture_output=True, timeout=120, check=False
            )
            assert twin.returncode == 2, twin.stderr.decode()
            said = twin.stderr.decode()
            assert "actor id 3 is already alive in run 'svc-test'" in said
            assert "give this actor another --id" in said and "stepping" not in said
            assert first.poll() is None, "the first actor goes on"
            status = query_status(s, Keys(RUN).status("actor", 3), ActorStatus)
            assert status is not None and status.refused == status.stale == 0
            first.terminate()
            assert first.wait(timeout=60) == 0
            while any(r.ok for r in s.liveliness().get(Keys(RUN).alive("actor", 3), timeout=1)):
                time.sleep(0.05)  # until the replay (the router here) has seen its token go
            # two started at once both pass the check: here the other one is a sender that holds
            # id 3 at the replay (inserted just now) and whose token the replay sees with the
            # new actor's, so that actor's chunks are refused and it stops
            ReplayClient(s, Keys(RUN)).insert(replace(made_chunk(3, 0, 0, 4, 0), sender=0xA))
            late = subprocess.run(
                actor_args(port, tmp_path, 1000), capture_output=True, timeout=120, check=False
            )
            assert late.returncode == 2, late.stderr.decode()
            assert "actor id 3 is taken" in late.stderr.decode()
            assert "held by another live process (incarnation 0xa)" in late.stderr.decode()
    finally:
        if first.poll() is None:
            first.kill()
        service.stop()
        print(first_log.read_text(errors="replace"), service.log.read_text(errors="replace"))


def test_an_actor_with_two_simulators_streams_each_robot_of_each_and_the_replay_checks_the_range(
    tmp_path: Path,
) -> None:
    """actor.envs = 2 (smoke: 1 robot each), overlap on, the forward compiled: robots 0 and 1
    are two streams, every chunk is stored once; a replay whose run has one simulator per
    actor refuses robot 1."""
    port = free_port()
    service = Service(tmp_path, port)
    service.start("--set", "actor.envs=2")
    two = ("--set", "actor.envs=2", "--set", "actor.overlap=on")
    try:
        done = subprocess.run(
            actor_args(port, tmp_path, 80, *two, "--set", "actor.compile=on"),
            capture_output=True, timeout=300, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr.decode()
        assert b"steps 2 simulators (2 robots), overlap on" in done.stderr
        assert b"policy forward compiled (as configured)" in done.stderr
        counters = json.loads(done.stdout.decode().strip().splitlines()[-1])
        assert counters["env_steps"] >= 80 and counters["policy_s"] > 0 and counters["compiled"]
        assert (counters["duplicates"], counters["refused"], counters["dropped"]) == (0, 0, 0)
        with zenoh.open(
            session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        ) as s:
            wait_alive(s)
            status = ReplayClient(s, Keys(RUN)).status()
        assert status.inserted == status.size == counters["transitions_sent"] > 0
        assert status.refused_by_reason == {}
        logged = [decode(r.payload, Chunk) for r in LogReader(RunPaths(tmp_path / RUN).replay_log)]
        assert {c.robot for c in logged} == {0, 1}  # one stream per simulator
        assert sum(c.steps for c in logged) == status.inserted
        assert service.stop() == 0
        service.start()  # the run's actors have one simulator each
        refused = subprocess.run(
            actor_args(port, tmp_path, 40, *two), capture_output=True, timeout=180, check=False
        )
        assert b"robot 1 of a run of 1 robots x 1 simulators per actor" in refused.stderr
    finally:
        if service.proc is not None and service.proc.poll() is None:
            service.stop()
        print(service.log.read_text(errors="replace"))


def test_an_overlapped_actor_stops_cleanly_on_sigterm_to_its_group_and_its_simulators_end(
    tmp_path: Path,
) -> None:
    """supervisord stops an actor's whole process group (stopasgroup): the simulators' process
    ignores the SIGTERM, the actor drains and closes it, exits 0, and every chunk it counted as
    sent is in the store."""
    port = free_port()
    service = Service(tmp_path, port)
    service.start("--set", "actor.envs=2")
    log = tmp_path / "actor.log"
    two = ("--set", "actor.envs=2", "--set", "actor.overlap=on")
    with log.open("wb") as err:
        actor = subprocess.Popen(
            actor_args(port, tmp_path, 1_000_000, *two), stdout=subprocess.PIPE, stderr=err,
            start_new_session=True,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while b"stepping" not in log.read_bytes() and time.monotonic() < deadline:
            assert actor.poll() is None, log.read_text(errors="replace")
            time.sleep(0.2)
        found = re.search(rb"simulators in process (\d+)", log.read_bytes())
        assert found is not None, log.read_text(errors="replace")
        child = int(found.group(1))
        time.sleep(3)  # some chunks sent
        os.killpg(actor.pid, signal.SIGTERM)
        out, _ = actor.communicate(timeout=120)
        assert actor.returncode == 0, log.read_text(errors="replace")
        counters = json.loads(out.decode().strip().splitlines()[-1])
        assert counters["overlap"] is True and counters["env_steps"] > 0
        assert (counters["dropped"], counters["duplicates"]) == (0, 0)
        with pytest.raises(ProcessLookupError):
            os.kill(child, 0)  # reaped by the actor, not left behind
        with zenoh.open(
            session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        ) as s:
            wait_alive(s)
            status = ReplayClient(s, Keys(RUN)).status()
        assert status.inserted == counters["transitions_sent"] > 0
    finally:
        if actor.poll() is None:
            os.killpg(actor.pid, signal.SIGKILL)
        service.stop()
        print(log.read_text(errors="replace"), service.log.read_text(errors="replace"))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_publication_is_applied_while_a_step_is_under_way(tmp_path: Path, precision: str) -> None:
    """Weights are taken on their own thread as they arrive, not at the step loop's next turn:
    with the loop held inside a step, a publication is still applied (the real node, its
    step made to wait until the test lets it go). Published as the learner does
    (:class:`WeightsOut`), a bf16 policy takes the bfloat16 payload and a float32 one the
    float32 payload (and the publisher sees which it is subscribed to); the step loop runs
    actor.step_nice below the weights thread."""
    port = free_port()
    service = Service(tmp_path, port)
    service.start()
    overrides = [
        f"run.name={RUN}", f"run.root_dir={tmp_path}", f"network.connect=tcp/127.0.0.1:{port}",
        "network.timeout_s=2", "actor.chunk_steps=16", "actor.drain_s=10",
        f"actor.precision={precision}", "actor.step_nice=3",
    ]  # fmt: skip
    node = ActorNode(load_config(preset="smoke", overrides=overrides), 3)
    inside, release = threading.Event(), threading.Event()
    step, nice = node.rollout.step, {}

    def held_step(eps: float) -> list[EpisodeEnd]:
        ended = step(eps)
        if node.rollout.counters.env_steps >= 5:  # a few steps first, then wait in one
            weights = next(t for t in threading.enumerate() if t.name == "weights").native_id
            for name, tid in (("step", threading.get_native_id()), ("weights", weights)):
                nice[name] = os.getpriority(os.PRIO_PROCESS, tid or 0)
            inside.set()
            release.wait(30)
        return ended

    node.rollout.step = held_step  # type: ignore[method-assign]
    serving = threading.Thread(target=node.serve, daemon=True)
    serving.start()
    source = build_network("tfdueling")
    made = {
        dtype: encode(Weights(7, 70, "tfdueling", weights_to_bytes(source, dtype)))
        for dtype in (torch.float32, torch.bfloat16)
    }
    asked: list[torch.dtype] = []

    def bf16() -> bytes:  # the learner's bfloat16 payload, made only when subscribed
        asked.append(torch.bfloat16)
        return made[torch.bfloat16]

    try:
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            assert inside.wait(60), "the actor never stepped"
            out = WeightsOut(s, Keys(RUN))
            deadline = time.monotonic() + 10
            while node.counters.weights_version != 7 and time.monotonic() < deadline:
                out.put(made[torch.float32], bf16)
                time.sleep(0.5)
            assert node.counters.weights_version == 7, "not applied while the step went on"
            assert out.subscribed() == {"bfloat16" if precision == "bf16" else "float32"}
            assert not release.is_set() and serving.is_alive()
    finally:
        release.set()
        node.stop.set()
        serving.join(timeout=60)
        service.stop()
    assert not serving.is_alive()
    assert nice["step"] == nice["weights"] + 3
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    assert bool(asked) == (precision == "bf16")
    for key, value in source.state_dict().items():  # exactly the payload of its precision,
        held = node.net.state_dict()[key]  # held in it: a bf16 policy's network is kept in bf16
        assert held.dtype == dtype and torch.equal(held, value.to(dtype)), key
