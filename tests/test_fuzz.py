"""A hostile peer on a real stack: for 60 s garbage goes to every key of a running `tfd up`
(router, replay, learner, one actor) and as the payload of queries, wildcard ones included.
Nothing it sends may end a process, reach the store or stop training; every service counts what
it refused (``rejected`` in its status)."""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import safetensors.numpy
import zenoh

from common.bus import session_config
from common.codec import compress
from common.model import build_network, weights_to_bytes
from common.wire import (
    MAX_VERSION_JUMP,
    Ack,
    Chunk,
    EpisodeEnd,
    Priorities,
    ReplayStatus,
    SampleRequest,
    Weights,
    WireError,
    decode,
    encode,
)
from services.up import status
from tests.test_up import start_stack, wait_for

RUN = "fuzz-test"
FUZZ_S = 60.0
FUZZ_ACTOR = 900  # ids the fuzzer's chunks claim (the stack's actor is 0)
rng = np.random.default_rng(7)


def tamper(msg: bytes, **changes: Any) -> bytes:
    body = msgpack.unpackb(msg, raw=False)
    body.update(changes)
    return bytes(msgpack.packb(body, use_bin_type=True))


def array(values: Any, dtype: str) -> dict[str, Any]:
    a = np.ascontiguousarray(np.asarray(values, dtype=dtype))
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def chunk(steps: int = 4, **fields: Any) -> Chunk:
    frame = compress(rng.integers(0, 255, (64, 64), dtype=np.uint8), "zstd")
    base: dict[str, Any] = {
        "actor": FUZZ_ACTOR, "seq": int(rng.integers(1 << 30)), "robot": 0, "episode": 0,
        "first_step": 0, "top": [frame] * (steps + 1), "fpv": [frame] * (steps + 1),
        "actions": np.zeros(steps, np.uint8), "rewards": np.zeros(steps, np.float32),
        "terminal": np.zeros(steps, bool), "incarnation": 5, "sender": 5,
    }  # fmt: skip
    return Chunk(**(base | fields))


def weights(tensors: bytes, version: int) -> bytes:
    incarnation = int(rng.integers(1, 10**9))
    return encode(Weights(version, 1, "tfdueling", tensors, incarnation=incarnation))


def payloads() -> dict[str, list[bytes]]:
    """Garbage by class: every one must be refused by whoever decodes it."""
    good = build_network("tfdueling", "cpu")
    named = {k: v.detach().numpy() for k, v in good.state_dict().items()}
    nan = {k: np.full_like(v, np.nan) for k, v in named.items()}
    half = {k: v.astype(np.float16) for k, v in named.items()}
    small_frame = compress(np.zeros((32, 32), np.uint8), "zstd")
    ok_chunk = encode(chunk())
    return {
        "empty": [b""],
        "random bytes": [rng.bytes(n) for n in (1, 7, 100, 5000)],
        "truncated msgpack": [ok_chunk[: len(ok_chunk) // 2], ok_chunk[:-1]],
        "oversized msgpack": [encode(chunk(steps=3000))],  # 3,000 steps > actor.chunk_steps
        "not a map": [msgpack.packb([1, 2, 3]), msgpack.packb("chunk")],
        "wrong kind": [encode(Ack(1, 2, 3)), encode(SampleRequest(8))],
        "wrong version": [tamper(ok_chunk, v=3), tamper(ok_chunk, v=99)],
        "NaN fields": [
            tamper(ok_chunk, rewards=array([np.nan] * 4, "<f4")),
            encode(Priorities(np.array([1, 2]), np.array([np.nan, 1.0], np.float32))),
            tamper(encode(EpisodeEnd(0, 1, 2, 1.0, True, 0, 10, 5)), score=math.nan),
            weights(safetensors.numpy.save(nan), 10),
        ],
        "negative fields": [
            tamper(ok_chunk, seq=-1),
            tamper(encode(ReplayStatus(1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 1)), inserted=-5),
            tamper(encode(SampleRequest(8)), batch=-8),
        ],
        "huge fields": [
            tamper(ok_chunk, actor=2**40),
            tamper(ok_chunk, robot=99),
            tamper(ok_chunk, first_step=2**62),
            tamper(encode(SampleRequest(8)), batch=10**9),
            weights(weights_to_bytes(good), 2**63 - 1),
            weights(weights_to_bytes(good), MAX_VERSION_JUMP * 50),
        ],
        "wrong dtype": [
            tamper(ok_chunk, rewards=array([0] * 4, "<f8")),
            tamper(ok_chunk, actions=array([0] * 4, "<i4")),
            weights(safetensors.numpy.save(half), 11),
        ],
        "bad frames": [
            encode(chunk(top=[b"\x28\xb5\x2f\xfd garbage"] * 5)),
            encode(chunk(top=[small_frame] * 5)),
        ],
    }


def replay_key(suffix: str) -> str:
    return f"tfd/{RUN}/{suffix}"


def supervised_pids(conf: Path) -> dict[str, str]:
    out = subprocess.run(
        [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(conf), "status"],
        capture_output=True, text=True, check=False,
    ).stdout  # fmt: skip
    pids = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[1] == "RUNNING" and parts[0] != "crashwatch":
            pids[parts[0].rpartition(":")[2]] = parts[3].rstrip(",")  # actors:actor-0
    return pids


def fuzz(session: zenoh.Session, seconds: float) -> tuple[Counter[str], int]:
    """Send every payload to every key (puts, and queries where a queryable may decode it) and
    as the payload of wildcard queries, round-robin, until ``seconds`` pass. Returns what was
    sent by class and the number of acks the replay gave (must stay 0)."""
    seen: set[str] = set()
    sub = session.declare_subscriber(f"tfd/{RUN}/**", lambda s: seen.add(str(s.key_expr)))
    time.sleep(3)  # the keys the stack uses now
    del sub
    keys = sorted(seen) + [replay_key(k) for k in (
        "weights", "replay/stats", "replay/priorities", "telemetry/episodes",
        "telemetry/poses", "telemetry/frames",
    )]  # fmt: skip
    queried = [replay_key(k) for k in ("replay/insert", "replay/sample", "weights/latest")]
    queried += [f"tfd/{RUN}/**", f"tfd/{RUN}/status/**", f"tfd/{RUN}/replay/*"]
    classes = payloads()
    sent: Counter[str] = Counter()
    acks = 0
    deadline = time.monotonic() + seconds
    cycle: Iterator[tuple[str, bytes]] = itertools.cycle(
        [(name, p) for name, group in classes.items() for p in group]
    )
    while time.monotonic() < deadline:
        name, payload = next(cycle)
        for key in sorted(set(keys)):
            session.put(key, payload)
        for key in queried:
            for reply in session.get(key, payload=payload, timeout=1.0):
                if reply.ok is not None:
                    try:
                        decode(reply.ok.payload.to_bytes(), Ack)
                    except WireError:
                        continue
                    acks += 1
        sent[name] += 1
        time.sleep(0.05)
    return sent, acks


def test_a_hostile_peer_ends_no_process_reaches_no_store_and_stops_no_training(
    tmp_path: Path,
) -> None:
    proc, config, _ = start_stack(tmp_path, RUN, 1, "viewer.enabled=false")
    conf = tmp_path / RUN / "supervisord.conf"
    trained: Callable[[dict[str, Any]], bool] = lambda s: (  # noqa: E731
        s.get("learner", {}).get("updates", 0) > 0
        and len(s["actors"]) == 1
        and s["actors"][0]["weights_version"] >= 1
    )
    try:
        before = wait_for(lambda: status(config), trained, 240, "the stack did not train")
        pids = supervised_pids(conf)
        assert set(pids) == {"router", "replay", "learner", "actor-0"}, pids
        with zenoh.open(session_config(config.network)) as session:
            sent, acks = fuzz(session, FUZZ_S)
        after = status(config)
        assert supervised_pids(conf) == pids, "a service was restarted"
        assert proc.poll() is None
        assert acks == 0, "the replay acknowledged (stored) a fuzzer's chunk"
        assert after["learner"]["updates"] > before["learner"]["updates"]
        assert after["actors"][0]["weights_version"] > before["actors"][0]["weights_version"]
        for name in ("replay", "learner"):
            assert sum(after[name]["rejected"].values()) > 0, (name, after[name])
        assert sum(after["actors"][0]["rejected"].values()) > 0, after["actors"][0]
        rejected = {
            "replay": after["replay"]["rejected"], "learner": after["learner"]["rejected"],
            "actor": after["actors"][0]["rejected"],
        }  # fmt: skip
        print(f"sent by class: {dict(sent)}\nrefused: {rejected}")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                proc.kill()
        subprocess.run(["pkill", "-9", "-f", f"{RUN}/config.toml"], check=False)
        for name in ("replay", "learner", "actor-0"):
            path = tmp_path / RUN / "logs" / f"{name}.log"
            if path.exists():
                print(f"--- {name}\n{path.read_text(errors='replace')[-3000:]}")
        os.sync()
