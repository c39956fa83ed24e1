"""The actor service against the real replay service on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from bench.harness import free_port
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
    time.sleep(8)  # the actor steps (and buffers) with no replay to talk to
    service = Service(tmp_path, port)
    service.start()
    try:
        out, err = actor.communicate(timeout=180)
        assert actor.returncode == 0, err.decode()
        counters = json.loads(out.decode().strip().splitlines()[-1])
        assert counters["env_steps"] == 150 and counters["resends"] > 0
        assert b"replay not answering" in err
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
