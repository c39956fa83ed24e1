"""The actor service against the real replay service on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from bench.harness import free_port, query_status
from common.bus import ReplayClient, session_config
from common.config import NetworkConfig
from common.model import build_network, weights_to_bytes
from common.wire import ActorStatus, Keys, Weights, decode, encode
from tests.test_replay_service import RUN, Service, wait_alive


def actor_args(port: int, root: Path, steps: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "services.cli", "actor", "--id", "3", "--steps", str(steps),
        "--preset", "smoke", "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
        "--set", f"network.connect=tcp/127.0.0.1:{port}", "--set", "network.timeout_s=2",
        "--set", "actor.chunk_steps=16", "--set", "actor.retry_s=0.2",
        "--set", "actor.drain_s=60", *extra,
    ]  # fmt: skip


def test_an_actor_buffers_while_the_replay_is_down_then_delivers_all(tmp_path: Path) -> None:
    port = free_port()
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 150), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    lines: list[bytes] = []
    assert actor.stderr is not None and actor.stdout is not None
    stderr = actor.stderr
    reader = threading.Thread(target=lambda: lines.extend(iter(stderr.readline, b"")))
    reader.start()
    deadline = time.monotonic() + 120  # the actor steps (and buffers) with no replay to talk to
    while not any(b"replay not answering" in line for line in lines):
        assert time.monotonic() < deadline and actor.poll() is None, b"".join(lines).decode()
        time.sleep(0.2)
    time.sleep(2)
    service = Service(tmp_path, port)
    service.start()
    try:
        actor.wait(timeout=180)
        out = actor.stdout.read()
        reader.join(timeout=10)
        err = b"".join(lines)
        assert actor.returncode == 0, err.decode()
        counters = json.loads(out.decode().strip().splitlines()[-1])
        assert counters["env_steps"] == 150 and counters["resends"] > 0
        conf = session_config(NetworkConfig(connect=f"tcp/127.0.0.1:{port}"))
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
        print(service.log.read_text(errors="replace"))


def test_an_actor_applies_weights_and_refuses_another_variant(tmp_path: Path) -> None:
    port = free_port()
    service = Service(tmp_path, port)
    service.start()
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 100000), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        conf = session_config(NetworkConfig(connect=f"tcp/127.0.0.1:{port}"))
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
            assert status.env_steps > 0
        actor.terminate()
        _, err = actor.communicate(timeout=60)
        assert actor.returncode == 0
        assert b"refused weights v9: variant 'tdueling', this actor runs 'tfdueling'" in err
    finally:
        if actor.poll() is None:
            actor.kill()
        service.stop()
    assert np.isfinite(version)


def test_under_back_pressure_an_actor_waits_for_the_limiter_and_a_clean_stop_loses_nothing(
    tmp_path: Path,
) -> None:
    port = free_port()
    service = Service(tmp_path, port)
    # no learner samples: once 20 are stored the limiter admits 2000 / 8 = 250 more, then holds
    service.start(
        "--set", "replay.samples_per_insert=8", "--set", "replay.rate_error_buffer=2000",
        "--set", "replay.capacity_transitions=5000",
    )  # fmt: skip
    actor = subprocess.Popen(
        actor_args(port, tmp_path, 100000, "--set", "actor.max_inflight_chunks=2"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        conf = session_config(NetworkConfig(connect=f"tcp/127.0.0.1:{port}"))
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
