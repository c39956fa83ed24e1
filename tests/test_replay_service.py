"""The replay service as a real process on loopback, talked to by real Zenoh sessions."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from bench import harness
from bench.harness import free_port
from common.bus import Prefetcher, ReplayClient, ReplayError, session_config
from common.codec import compress
from common.config import NetworkConfig
from common.wire import Ack, Chunk, ErrorReply, Keys, Sample, decode, encode
from services.replay.duplicates import WINDOW_SEQS
from services.replay.flow import RateLimiter

RUN = "svc-test"


class Service:
    """`tfd replay` in a subprocess; its log is printed if a test fails."""

    def __init__(self, root: Path, port: int) -> None:
        self.root, self.port = root, port
        self.log = root / "replay.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, *extra: str) -> None:
        args = [
            sys.executable, "-m", "services.cli", "replay", "--preset", "smoke",
            "--set", f"run.name={RUN}", "--set", f"run.root_dir={self.root}",
            "--set", f"network.listen=tcp/127.0.0.1:{self.port}", "--set", "network.mode=peer",
            "--set", "replay.min_size_transitions=20", "--set", "replay.capacity_transitions=500",
            "--set", "replay.samples_per_insert=-1", "--set", "learner.n_step=1", *extra,
        ]  # fmt: skip
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)

    def stop(self, timeout: float = 20) -> int:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)


@pytest.fixture
def service(tmp_path: Path) -> Iterator[Service]:
    svc = Service(tmp_path, free_port())
    svc.start()
    try:
        yield svc
    finally:
        if svc.proc is not None and svc.proc.poll() is None:
            svc.proc.kill()
        print(svc.log.read_text(errors="replace"))  # shown by pytest when a test fails


@pytest.fixture
def session(service: Service) -> Iterator[zenoh.Session]:
    with zenoh.open(
        session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{service.port}"))
    ) as s:
        wait_alive(s)
        yield s


def wait_alive(s: zenoh.Session, timeout: float = 30) -> None:
    """Until the replay's liveliness token is seen (no sleeps standing in for readiness)."""
    harness.wait_alive(s, Keys(RUN).alive("replay"), timeout)


def chunk(actor: int, seq: int, first_step: int, steps: int, base: int) -> Chunk:
    context = min(first_step, 3) + 1
    frames = [
        compress(np.full((64, 64), (base + k) % 256, np.uint8), "zstd")
        for k in range(first_step - context + 1, first_step + steps + 1)
    ]
    return Chunk(
        actor=actor, seq=seq, robot=0, episode=0, first_step=first_step, top=frames, fpv=frames,
        actions=np.zeros(steps, np.uint8), rewards=np.full(steps, float(actor), np.float32),
        terminal=np.zeros(steps, bool),
    )  # fmt: skip


def test_inserts_duplicates_sampling_and_restart(service: Service, session: zenoh.Session) -> None:
    a = ReplayClient(session, Keys(RUN), timeout_s=10)
    with zenoh.open(
        session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{service.port}"))
    ) as s2:
        b = ReplayClient(s2, Keys(RUN), timeout_s=10)
        assert a.insert(chunk(0, 0, 0, 16, base=0)).stored == 16
        assert b.insert(chunk(1, 0, 0, 16, base=100)).stored == 16
        again = b.insert(chunk(1, 0, 0, 16, base=100))  # a resend after a lost ack
        assert again.duplicate and again.stored == 0
        assert a.insert(chunk(0, 1, 16, 8, base=0)).stored == 8
    status = a.status()
    assert status.size == 40 and status.duplicates == 1
    sample = a.sample(32)
    assert len(sample.ids) == 32 and set(sample.ids.tolist()) <= set(range(40))
    assert {float(r) for r in sample.rewards} <= {0.0, 1.0}

    before = a.status()
    assert before.sampled == 32
    assert service.stop() == 0  # SIGTERM: snapshot, clean exit
    assert (service.root / RUN / "replay.snap").exists()
    service.start()
    wait_alive(session)
    restored = a.status(timeout_s=20)
    for key in ("size", "inserted", "sampled", "frames_held", "frame_bytes"):
        assert getattr(restored, key) == getattr(before, key), key
    assert a.insert(chunk(1, 0, 0, 16, base=100)).duplicate  # the filter survived the restart
    assert a.insert(chunk(0, 2, 24, 4, base=0)).stored == 4  # the open stream continues


def insert_bytes(session: zenoh.Session, payload: bytes) -> ErrorReply:
    """Send ``payload`` as it is to the insert key (bytes no client sends); the error reply."""
    for reply in session.get(Keys(RUN).insert, payload=payload, timeout=10):
        assert reply.err is not None, "the replay accepted bad input"
        return decode(reply.err.payload.to_bytes(), ErrorReply)
    raise TimeoutError("the replay did not answer")


def test_bad_input_is_rejected_and_counted(session: zenoh.Session) -> None:
    client = ReplayClient(session, Keys(RUN), timeout_s=10)
    assert insert_bytes(session, b"\xc1 not msgpack").reason == "malformed"
    good = chunk(0, 0, 0, 4, base=0)
    bad_shape = Chunk(**{**good.__dict__, "top": good.top[:-1]})
    with pytest.raises(ReplayError, match="rejected \\(shape"):
        client.insert(bad_shape)
    old_version = msgpack.packb({**msgpack.unpackb(encode(good)), "v": 0}, use_bin_type=True)
    assert insert_bytes(session, old_version).reason == "version"
    assert client.insert(good).stored == 4  # still serving, nothing of the bad ones stored
    status = client.status()
    assert status.size == 4
    assert status.refused_by_reason == {"malformed": 1, "shape": 1, "version": 1}
    assert status.rejected == {"replay/insert": 3}


def test_chunks_outside_what_the_run_allows_are_refused_as_range(
    session: zenoh.Session,
) -> None:
    client = ReplayClient(session, Keys(RUN), timeout_s=10)
    good = chunk(0, 0, 0, 4, base=0)
    small = compress(np.zeros((32, 32), np.uint8), "zstd")
    refused = {
        "robot 2 of a run of 1 robots": replace(good, robot=2),
        "actor id 5000 > replay.max_actor_id": replace(good, actor=5000),
        "steps up to 201 > world.max_steps 200": chunk(0, 0, 197, 4, base=0),
        "frame 0: zstd frame decodes to 1024 bytes": replace(good, top=[small, *good.top[1:]]),
        "frame 9: corrupt zstd frame": replace(good, fpv=[*good.fpv[:-1], b"junk"]),
    }
    for said, bad in refused.items():
        with pytest.raises(ReplayError, match=f"rejected \\(range: .*{said}") as err:
            client.insert(bad)
        assert err.value.reason == "range"
    long = chunk(0, 1, 0, 33, base=0)  # actor.chunk_steps is 32
    with pytest.raises(ReplayError, match="33 steps > actor.chunk_steps"):
        client.insert(long)
    assert client.insert(good).stored == 4
    status = client.status()
    assert status.size == 4 and status.refused_by_reason == {"range": 6}


def test_idle_streams_are_closed_and_their_frames_freed(tmp_path: Path) -> None:
    svc = Service(tmp_path, free_port())
    svc.start(
        "--set", "replay.stream_idle_s=1", "--set", "replay.capacity_transitions=16",
        "--set", "replay.min_size_transitions=1",
    )  # fmt: skip
    try:
        with zenoh.open(
            session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{svc.port}"))
        ) as s:
            wait_alive(s)
            client = ReplayClient(s, Keys(RUN), timeout_s=10)
            client.insert(chunk(1, 0, 0, 16, base=0))
            client.insert(chunk(2, 0, 0, 16, base=100))  # evicts every transition of actor 1
            held = client.status().frames_held  # actor 2's, and actor 1's last four frames
            deadline = time.monotonic() + 20  # both streams closed, in one sweep or in two
            while _streams_closed(svc) < 2 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert _streams_closed(svc) == 2
            assert client.status().frames_held == held - 4  # actor 2's are still sampled
            assert client.insert(chunk(1, 1, 16, 8, base=0)).stored == 8  # reopened from context
        assert svc.stop() == 0
    finally:
        if svc.proc is not None and svc.proc.poll() is None:
            svc.proc.kill()
        print(svc.log.read_text(errors="replace"))


def _streams_closed(svc: Service) -> int:
    """The streams the replay's log says it closed as idle, over all its sweeps."""
    found = re.findall(r"closed (\d+) streams idle for over", svc.log.read_text(errors="replace"))
    return sum(int(n) for n in found)


def test_a_second_process_under_a_live_actor_id_is_refused_and_so_is_a_stale_chunk(
    session: zenoh.Session,
) -> None:
    client, keys = ReplayClient(session, Keys(RUN), timeout_s=10), Keys(RUN)

    def made(seq: int, incarnation: int, sender: int) -> Chunk:
        return replace(chunk(7, seq, 0, 4, base=0), incarnation=incarnation, sender=sender)

    def until_accepted(c: Chunk) -> Ack:
        """Insert ``c`` until the replay has seen the token change (it arrives on its own)."""
        deadline = time.monotonic() + 10
        while True:
            try:
                return client.insert(c)
            except ReplayError as exc:
                assert exc.reason == "incarnation" and time.monotonic() < deadline, exc
                time.sleep(0.05)

    token = session.liveliness().declare_token(keys.alive("actor", 7))  # actor 7 is alive
    until_accepted(made(0, 0xA, 0xA))  # process 0xA holds actor id 7
    with pytest.raises(ReplayError, match=r"incarnation: actor id 7 is held by another live "
                       r"process \(incarnation 0xa\); this sender is 0xb") as err:  # fmt: skip
        client.insert(made(0, 0xB, 0xB))
    assert err.value.reason == "incarnation"
    assert client.insert(made(1, 0xA, 0xA)).stored == 4  # the holder goes on
    del token  # undeclared: 0xA's process is gone; its successor 0xB starts
    token = session.liveliness().declare_token(keys.alive("actor", 7))
    # 0xB first resends what 0xA left unacknowledged: under 0xA's name, sent by 0xB
    assert until_accepted(made(1, 0xA, 0xB)).duplicate
    assert client.insert(made(0, 0xB, 0xB)).stored == 4  # then its own, from seq 0
    with pytest.raises(ReplayError, match="incarnation: actor id 7 is held"):
        client.insert(made(2, 0xA, 0xA))  # 0xA again, while 0xB is live: refused
    assert client.insert(made(WINDOW_SEQS + 10, 0xB, 0xB)).stored == 4
    with pytest.raises(ReplayError, match=r"stale: chunk 1 of actor 7 incarnation 0xb") as err:
        client.insert(made(1, 0xB, 0xB))  # below 0xB's window: neither stored nor a duplicate
    assert err.value.reason == "stale"
    status = client.status()
    assert status.size == 16 and status.duplicates == 1
    assert status.refused_by_reason["incarnation"] >= 2 and status.refused_by_reason["stale"] == 1
    del token


def test_corrupt_snapshot_stops_the_start_unless_told(tmp_path: Path) -> None:
    svc = Service(tmp_path, free_port())
    snap = tmp_path / RUN / "replay.snap"
    snap.parent.mkdir(parents=True)
    snap.write_bytes(b"TFDSNAP\x01 but then garbage")
    svc.start()
    assert svc.proc is not None and svc.proc.wait(timeout=60) == 2
    assert "replay.snap: damaged snapshot header" in svc.log.read_text()
    assert snap.read_bytes().endswith(b"garbage")  # kept as it was
    svc.start("--start-empty")
    try:
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{svc.port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            assert ReplayClient(s, Keys(RUN)).status().size == 0
        assert svc.stop() == 0
    finally:
        if svc.proc.poll() is None:
            svc.proc.kill()


def test_a_request_no_replay_answers_says_it_ended_early(session: zenoh.Session) -> None:
    client = ReplayClient(session, Keys("no-such-run"), timeout_s=8)
    started = time.monotonic()
    with pytest.raises(ReplayError, match=r"no reply; the request ended after .* of its 8") as err:
        client.status()  # no queryable matches: Zenoh ends the request at once
    assert err.value.timed_out and time.monotonic() - started < 4
    assert ReplayClient(session, Keys(RUN), timeout_s=8).status().size == 0  # the real one


def test_samples_wait_for_the_minimum_size_and_prefetch(session: zenoh.Session) -> None:
    client = ReplayClient(session, Keys(RUN), timeout_s=10)
    client.insert(chunk(0, 0, 0, 10, base=0))
    started, answered = time.monotonic(), client.answered_at
    with pytest.raises(ReplayError, match=r"rejected \(timeout") as err:
        client.sample(4, timeout_s=1.0)  # 10 < min size 20: the reply is held back...
    held_s = time.monotonic() - started
    assert err.value.timed_out and err.value.reason == "timeout"  # ... and says so: ask again
    assert 0.4 <= held_s < 1.0  # within the asker's timeout, so it hears the replay is there
    assert client.answered_at > answered and client.silent_s() is None
    client.insert(chunk(0, 1, 10, 10, base=0))  # now 20: the held-back request is not served
    assert client.status().sampled == 0

    def fetch(rows: int) -> Sample:
        return client.sample(rows, timeout_s=2.0)

    prefetch = Prefetcher(fetch, 8, 0.99, 64, "zstd", depth=2, batches_per_request=3)
    try:
        client.insert(chunk(0, 2, 20, 10, base=0))
        for _ in range(4):  # one query brings 3 batches of 8
            batch = prefetch.next(timeout_s=20)
            assert batch.top.shape == (8, 4, 64, 64) and batch.weights.tolist() == [1.0] * 8
            assert set(batch.ids.tolist()) <= set(range(30))
    finally:
        prefetch.close()


def test_rate_limiter_rules() -> None:
    limiter = RateLimiter(samples_per_insert=2.0, min_size=10, buffer=8)
    assert limiter.can_insert(inserted=5, sampled=0, size=5)
    assert not limiter.can_sample(inserted=5, sampled=0, size=5, batch=4)  # below min size
    assert limiter.can_sample(inserted=14, sampled=0, size=14, batch=4)  # 8 owed, 4 taken
    assert not limiter.can_sample(inserted=14, sampled=8, size=14, batch=12)  # learner ahead
    assert limiter.can_insert(inserted=14, sampled=0, size=14)  # 8 owed: at the buffer
    assert not limiter.can_insert(inserted=15, sampled=0, size=15)  # actors ahead
    off = RateLimiter(samples_per_insert=-1, min_size=10, buffer=8)
    assert off.can_insert(1000, 0, 1000) and off.can_sample(1000, 10**6, 1000, 32)
