"""The chunks an actor kept in its spool at its last stop wait on disk until they are delivered:
a restarted actor that finds no replay steps (alive, stepping, its own new chunks trimmed by
the small outage buffer) and, once the replay is up, delivers every spooled chunk."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import time
from pathlib import Path

import zenoh

from bench import harness
from bench.harness import free_port
from common.bus import ReplayClient, ReplayError, session_config
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import ActorStatus, Keys
from services.actor.spool import Spool
from tests.test_actor_service import actor_args
from tests.test_learner_service import status_of, wait_for
from tests.test_replay_service import RUN, Service, chunk, wait_alive

KEYS = Keys(RUN)
SPOOLED = [dataclasses.replace(chunk(3, k, 16 * k, 16, base=7), incarnation=99) for k in range(12)]


def actor_status(s: zenoh.Session) -> ActorStatus | None:
    return status_of(s, KEYS.status("actor", 3), ActorStatus)


def resend(client: ReplayClient, deadline: float) -> list[bool]:
    """Each spooled chunk sent again by hand: whether the replay already held it (it refuses
    while the stopped actor's claim on id 3 has not ended yet)."""
    held: list[bool] = []
    for c in SPOOLED:
        while True:
            try:
                held.append(client.insert(c).duplicate)
                break
            except ReplayError as exc:
                assert exc.reason == "incarnation" and time.monotonic() < deadline, exc
                time.sleep(0.2)
    return held


def test_spooled_chunks_outlast_an_outage_and_the_actor_steps_meanwhile(tmp_path: Path) -> None:
    spool = Spool(RunPaths(tmp_path / RUN).actor_spool(3))
    for c in SPOOLED:  # what an earlier run of actor 3 left undelivered
        spool.add(c)
    spool.close()
    port = free_port()  # the router's: the actor, and later the replay, are its clients
    router = subprocess.Popen(
        harness.tfd_argv("router", "--set", f"network.listen=tcp/127.0.0.1:{port}"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    logs = tmp_path / "actor.log"
    args = actor_args(port, tmp_path, 10**6, "--set", "actor.outage_buffer_chunks=2")
    with open(logs, "ab") as log:
        actor = subprocess.Popen(args, stdout=log, stderr=log)
    service = Service(tmp_path, port)
    conf = session_config(NetworkConfig(mode="client", connect=f"tcp/127.0.0.1:{port}"))
    try:
        with zenoh.open(conf) as s:

            def stepping_and_trimming() -> bool:
                st = actor_status(s)
                return st is not None and st.env_steps > 0 and st.dropped > 0

            wait_for(stepping_and_trimming, 120, "the actor never stepped through the outage")
            service.start(
                "--set", "network.mode=client", "--set", f"network.connect=tcp/127.0.0.1:{port}"
            )
            wait_alive(s)
            client = ReplayClient(s, KEYS, timeout_s=10)
            wait_for(lambda: client.status().inserted >= 16 * len(SPOOLED), 120, "no delivery")
            actor.send_signal(signal.SIGTERM)
            assert actor.wait(timeout=60) == 0
            held = resend(client, time.monotonic() + 30)
        assert held == [True] * len(SPOOLED), f"spooled chunks not delivered: {held}"
    finally:
        if actor.poll() is None:
            actor.kill()
        if service.proc is not None:
            service.stop()
            print(service.log.read_text(errors="replace"))
        harness.stop(router)
        print(logs.read_text(errors="replace"))
