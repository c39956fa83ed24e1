"""Replay, actor and learner as real processes on loopback: training flows end to end."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from bench.harness import free_port
from common.bus import session_config
from common.config import NetworkConfig
from common.wire import ActorStatus, Keys, LearnerStatus, M, decode
from tests.test_actor_service import actor_args
from tests.test_replay_service import RUN, Service, wait_alive

FAST = [
    "--set", "learner.batch_size=8", "--set", "learner.batches_per_request=2",
    "--set", "learner.publish_every_updates=5", "--set", "replay.min_size_transitions=100",
]  # fmt: skip


def learner_args(port: int, root: Path) -> list[str]:
    return [
        sys.executable, "-m", "services.cli", "learner", "--preset", "smoke",
        "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
        "--set", f"network.connect=tcp/127.0.0.1:{port}", *FAST,
    ]  # fmt: skip


def status_of(s: zenoh.Session, key: str, expected: type[M]) -> M | None:
    for reply in s.get(key, timeout=2):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expected)
    return None


def wait_for(check: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.5)
    raise TimeoutError(what)


def test_training_flows_and_a_restarted_learner_resumes(tmp_path: Path) -> None:
    port = free_port()
    replay = Service(tmp_path, port)
    replay.start(*FAST[2:4], *FAST[6:])
    logs = tmp_path / "learner.log"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        with open(logs, "ab") as log:
            learner = subprocess.Popen(learner_args(port, tmp_path), stdout=log, stderr=log)
            procs.append(learner)
            actor = subprocess.Popen(
                actor_args(port, tmp_path, 10**6, *FAST), stdout=log, stderr=log
            )
            procs.append(actor)
        conf = session_config(NetworkConfig(connect=f"tcp/127.0.0.1:{port}"))
        keys = Keys(RUN)
        with zenoh.open(conf) as s:
            wait_alive(s)

            def learned() -> bool:
                st = status_of(s, keys.status("learner"), LearnerStatus)
                return st is not None and st.weights_version >= 2

            wait_for(learned, 180, "the learner never published weights twice")
            first = status_of(s, keys.status("learner"), LearnerStatus)
            assert first is not None and first.updates >= 10

            def actor_caught_up() -> bool:
                a = status_of(s, keys.status("actor", 3), ActorStatus)
                return a is not None and a.weights_version >= 2

            wait_for(actor_caught_up, 60, "the actor never applied the learner's weights")
            learner.send_signal(signal.SIGTERM)
            assert learner.wait(timeout=60) == 0
            assert (tmp_path / RUN / "checkpoint.safetensors").exists()
            with open(logs, "ab") as log:
                again = subprocess.Popen(learner_args(port, tmp_path), stdout=log, stderr=log)
            procs.append(again)

            def resumed() -> bool:
                st = status_of(s, keys.status("learner"), LearnerStatus)
                return st is not None and st.updates > first.updates

            wait_for(resumed, 120, "the restarted learner did not continue its update count")
        assert "resumed" in logs.read_text()
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
        replay.stop()
        print(logs.read_text(errors="replace"))
        print(replay.log.read_text(errors="replace"))
    episodes = (tmp_path / RUN / "episodes.jsonl").read_text().splitlines()
    assert episodes, "the learner records the actors' finished episodes"
