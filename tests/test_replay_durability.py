"""An acknowledged chunk survives SIGKILL: a real `tfd replay` is killed while a client inserts in
a tight loop, at moments picked by watching its files (inside a log append, while a snapshot is
being written, between a snapshot's rename and the deletion of the log it holds), and each
restart must hold every acknowledged chunk, by count and by content."""

from __future__ import annotations

import functools
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bench.harness import free_port
from common.bus import ReplayClient, ReplayError, session_config
from common.codec import compress, decompress
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import Chunk, Keys, encode
from services.replay import snapshot
from services.replay.log import RECORD_HEADER, SEGMENT_HEADER, LogReader, segment_numbers
from tests.test_replay_service import RUN, Service, wait_alive

CAPACITY = 40_000
FLAGS = (
    "--set", f"replay.capacity_transitions={CAPACITY}", "--set", "replay.min_size_transitions=1",
    # one long episode of long chunks: allowed by the replay's range checks
    "--set", "actor.chunk_steps=1024", "--set", "world.max_steps=100000000",
)  # fmt: skip
SNAPSHOTS_AT_ONCE = ("--set", "replay.snapshot_interval_s=0.2")  # one after another
NO_SNAPSHOTS = ("--set", "replay.snapshot_interval_s=3600")


@functools.cache
def frame(t: int) -> bytes:
    """Step ``t``'s frame: 16 rows of noise (~1 KB, it does not compress away) and ``t % 256``
    in its corner."""
    pixels = np.zeros((64, 64), np.uint8)
    pixels[:16] = np.random.default_rng(t).integers(0, 256, (16, 64), dtype=np.uint8)
    pixels[0, 0] = t % 256
    return compress(pixels, "zstd")


def chunk(seq: int, steps: int) -> Chunk:
    """Steps ``seq * steps ...`` of one robot's episode; step ``t`` has reward ``t``."""
    first = seq * steps
    context = min(first, 3) + 1
    frames = [frame(t) for t in range(first - context + 1, first + steps + 1)]
    return Chunk(
        actor=0, seq=seq, robot=0, episode=0, first_step=first, top=frames, fpv=frames,
        actions=np.zeros(steps, np.uint8),
        rewards=np.arange(first, first + steps, dtype=np.float32),
        terminal=np.zeros(steps, bool),
    )  # fmt: skip


class Feeder(threading.Thread):
    """Inserts chunks ``first, first + 1, ...`` (at most up to ``last``) one after another until
    the replay stops answering; remembers what was acknowledged and what was in flight."""

    def __init__(self, client: ReplayClient, steps: int, first: int, last: int) -> None:
        super().__init__(daemon=True)
        self.client, self.steps, self.seq, self.last = client, steps, first, last
        self.acked: list[int] = []
        self.sizes: dict[int, int] = {}  # seq: wire bytes, as logged
        self.wrong: list[str] = []

    def run(self) -> None:
        while self.seq <= self.last:
            c = chunk(self.seq, self.steps)
            self.sizes[self.seq] = len(encode(c))
            try:
                ack = self.client.insert(c, timeout_s=3)
            except ReplayError:
                return  # killed: this seq was in flight
            if ack.stored != self.steps:
                self.wrong.append(f"{ack}")
            self.acked.append(self.seq)
            self.seq += 1


@pytest.fixture
def replay(tmp_path: Path, request: pytest.FixtureRequest) -> Service:
    """A replay, not started; at the end killed if still running, and its log printed."""
    svc = Service(tmp_path, free_port())
    request.addfinalizer(lambda: _kill_and_print(svc))
    return svc


def _kill_and_print(svc: Service) -> None:
    if svc.proc is not None and svc.proc.poll() is None:
        svc.proc.kill()
    if svc.log.exists():
        print(svc.log.read_text(errors="replace"))  # shown by pytest when a test fails


def connect(svc: Service) -> zenoh.Session:
    return zenoh.open(
        session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{svc.port}"))
    )


def paths(svc: Service) -> RunPaths:
    return RunPaths(svc.root / RUN)


class Trial:
    """Rounds of start, insert in a tight loop, SIGKILL at a moment, restart and check."""

    def __init__(self, svc: Service, steps: int, *flags: str) -> None:
        self.svc, self.steps, self.flags = svc, steps, flags
        self.held: set[int] = set()  # the chunks the replay holds after the last check

    def kill_at(self, moment: Callable[[Feeder], bool], timeout_s: float = 20) -> bool:
        """One round up to the kill; True if ``moment`` came (else the kill came at the end)."""
        svc = self.svc
        svc.start(*FLAGS, *self.flags)
        assert svc.proc is not None
        with connect(svc) as s:
            wait_alive(s)
            first = max(self.held, default=-1) + 1
            last = CAPACITY // self.steps - 1
            self.feeder = Feeder(ReplayClient(s, Keys(RUN), 10), self.steps, first, last)
            self.feeder.start()
            deadline = time.monotonic() + timeout_s
            while not (caught := moment(self.feeder)) and time.monotonic() < deadline:
                pass
            svc.proc.send_signal(signal.SIGKILL)
            svc.proc.wait(timeout=10)
            self.feeder.join(timeout=20)
        assert not self.feeder.wrong
        return caught

    def check(self) -> None:
        """Restart: every acknowledged chunk is there (the one in flight may be too), counted
        by the status and read back, after a clean stop, from the snapshot."""
        self.svc.start(*FLAGS, *NO_SNAPSHOTS)
        with connect(self.svc) as s:
            wait_alive(s)
            status = ReplayClient(s, Keys(RUN)).status(timeout_s=20)
        assert self.svc.stop() == 0
        steps, acked = self.steps, self.held | set(self.feeder.acked)
        held = acked | {self.feeder.seq} if status.inserted > len(acked) * steps else acked
        assert status.inserted == status.size == len(held) * steps
        store = snapshot.read(paths(self.svc).replay_snapshot).store
        sample = store.gather(np.arange(store.size))
        t = sample.rewards.astype(np.int64)
        assert sorted(t.tolist()) == [q * steps + k for q in sorted(held) for k in range(steps)]
        values = np.array([int(decompress(b, codec="zstd")[0, 0]) for b in sample.top])
        stacks = values[sample.index]  # [N, 5]: the frames of s and s' of each transition
        assert (stacks == np.maximum(t[:, None] + np.arange(-3, 2), 0) % 256).all()
        self.held = held

    def until(self, moment: Callable[[Feeder], bool], landed: Callable[[], bool]) -> bool:
        """Rounds (at most 4, each checked) until a kill at ``moment`` has ``landed()`` (looked
        at right after the kill, before the restart); whether one did."""
        for _ in range(4):
            caught = self.kill_at(moment) and landed()
            self.check()
            if caught:
                return True
        return False


def torn_tails(folder: Path) -> list[tuple[Path, int]]:
    reader = LogReader(folder)
    for _ in reader:
        pass
    return reader.torn


def test_kill_in_the_middle_of_a_log_append(replay: Service) -> None:
    trial = Trial(replay, 1024, *NO_SNAPSHOTS)  # 2 MB records: the file is seen growing
    folder = paths(replay).replay_log

    def mid_append(feeder: Feeder) -> bool:
        numbers = segment_numbers(folder)
        if not numbers or not feeder.acked:
            return False
        ends, end = {SEGMENT_HEADER.size}, SEGMENT_HEADER.size
        for seq in range(feeder.acked[0], feeder.seq + 1):
            end += RECORD_HEADER + feeder.sizes.get(seq, 0)
            ends.add(end)
        try:
            return (folder / f"{numbers[-1]:016d}.seg").stat().st_size not in ends
        except FileNotFoundError:
            return False

    landed = trial.until(mid_append, lambda: bool(torn_tails(folder)))
    assert landed, "no kill landed inside a log append"


def test_kill_during_a_snapshot_write(replay: Service) -> None:
    trial = Trial(replay, 32, *SNAPSHOTS_AT_ONCE)  # a store of ~10 MB, one snapshot after another
    tmp = paths(replay).replay_snapshot.with_name("replay.snap.tmp")
    writing = trial.until(
        lambda feeder: len(feeder.acked) >= 150 and tmp.exists(),
        tmp.exists,  # still there: the rename never came
    )
    assert writing, "no kill landed inside a snapshot write"


def test_kill_between_a_snapshot_and_the_deletion_of_its_log(replay: Service) -> None:
    trial = Trial(replay, 32, *SNAPSHOTS_AT_ONCE)
    snap, folder = paths(replay).replay_snapshot, paths(replay).replay_log
    last: dict[str, object] = {}

    def compacting(feeder: Feeder) -> bool:
        inode = snap.stat().st_ino if snap.exists() else -1
        if last.get("feeder") is not feeder:  # a new round
            last.update(feeder=feeder, inode=inode)
        if inode == last["inode"]:
            return False
        last["inode"] = inode  # a new snapshot is in place: is the log it holds still there?
        return len(feeder.acked) >= 50 and len(segment_numbers(folder)) > 1

    def log_held_is_left() -> bool:
        log_next = int(snapshot.read(snap).extra["log_next"][0])
        return min(segment_numbers(folder)) < log_next

    assert trial.until(compacting, log_held_is_left), "no kill landed before the compaction"
