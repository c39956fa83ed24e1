"""The replay's log and durability, in process: records, torn tails, corruption, segments, and a
restore from snapshot + log after every kind of interrupted write (simulated on the files)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.codec import compress, decompress
from common.config import Config, ReplayConfig, RunConfig
from common.run_record import RunPaths
from common.wire import Chunk, encode
from services.replay.durability import Durability, store_chunk
from services.replay.log import (
    RECORD_HEADER,
    SEGMENT_HEADER,
    LogError,
    LogReader,
    SegmentWriter,
    delete_segments,
    segment_numbers,
    segment_path,
)
from services.replay.storage import FrameStore


def payloads(count: int, size: int = 100) -> list[bytes]:
    return [bytes([k % 256]) * (size + k) for k in range(count)]


def read_all(folder: Path, first: int = 0) -> tuple[list[bytes], LogReader]:
    reader = LogReader(folder, first)
    return [r.payload for r in reader], reader


def write_segment(folder: Path, number: int, records: list[bytes]) -> Path:
    writer = SegmentWriter(folder, number)
    for payload in records:
        writer.append(payload)
    writer.close()
    return segment_path(folder, number)


def test_records_come_back_in_order_across_segments(tmp_path: Path) -> None:
    writer = SegmentWriter(tmp_path, 0)
    first, second = payloads(3), payloads(2, size=7)
    for p in first:
        writer.append(p)
    assert writer.rotate() == 1
    for p in second:
        writer.append(p)
    writer.sync()
    writer.close()
    assert segment_numbers(tmp_path) == [0, 1]
    got, reader = read_all(tmp_path)
    assert got == first + second and reader.torn == []
    assert (reader.records, reader.payload_bytes) == (5, sum(map(len, first + second)))
    offsets = [r.offset for r in LogReader(tmp_path, first=1)]
    assert offsets == [SEGMENT_HEADER.size, SEGMENT_HEADER.size + RECORD_HEADER + 7]
    size = SEGMENT_HEADER.size + sum(RECORD_HEADER + len(p) for p in first)
    assert segment_path(tmp_path, 0).stat().st_size == size


@pytest.mark.parametrize("cut", [1, RECORD_HEADER - 1, RECORD_HEADER, RECORD_HEADER + 50])
def test_a_record_cut_short_is_a_torn_tail_and_dropped(tmp_path: Path, cut: int) -> None:
    records = payloads(3)
    path = write_segment(tmp_path, 0, records)
    last = path.stat().st_size - RECORD_HEADER - len(records[-1])
    os.truncate(path, last + cut)  # killed in the middle of writing the last record
    got, reader = read_all(tmp_path)
    assert got == records[:2]
    assert reader.torn == [(path, last)]


def test_a_bad_last_record_or_zeros_after_it_are_torn_tails(tmp_path: Path) -> None:
    records = payloads(3)
    path = write_segment(tmp_path, 0, records)
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 0xFF  # the last record's payload: its checksum fails and nothing follows it
    path.write_bytes(bytes(raw))
    assert read_all(tmp_path)[0] == records[:2]
    path = write_segment(tmp_path, 1, records)
    with open(path, "ab") as f:
        f.write(bytes(4096))  # a power loss can leave the file longer, filled with zeros
    got, reader = read_all(tmp_path, first=1)
    assert got == records and len(reader.torn) == 1


def test_a_corrupt_record_before_the_tail_names_the_file_and_offset(tmp_path: Path) -> None:
    records = payloads(3)
    path = write_segment(tmp_path, 0, records)
    second = SEGMENT_HEADER.size + RECORD_HEADER + len(records[0])
    raw = bytearray(path.read_bytes())
    raw[second + RECORD_HEADER + 5] ^= 0xFF  # inside the second record's payload
    path.write_bytes(bytes(raw))
    with pytest.raises(LogError, match=rf"0000000000000000\.seg: record at offset {second} fails"):
        read_all(tmp_path)
    raw[second + RECORD_HEADER + 5] ^= 0xFF
    raw[second] ^= 0x01  # its length: the header's own checksum catches it
    path.write_bytes(bytes(raw))
    with pytest.raises(LogError, match=rf"corrupt record header at offset {second}"):
        read_all(tmp_path)
    segment_path(tmp_path, 1).write_bytes(b"not a segment, but long enough")
    with pytest.raises(LogError, match="not replay log segment 1"):
        read_all(tmp_path, first=1)


def test_rotation_deletion_and_numbering(tmp_path: Path) -> None:
    writer = SegmentWriter(tmp_path / "log", 3)
    writer.append(b"a")
    assert [writer.rotate(), writer.rotate()] == [4, 5]
    assert writer.bytes_since_rotate == 0
    writer.append(b"bc")
    assert writer.bytes_since_rotate == RECORD_HEADER + 2
    writer.sync()  # the rotated segments too, and the folder
    assert segment_numbers(tmp_path / "log") == [3, 4, 5]
    assert delete_segments(tmp_path / "log", below=5) == 2
    assert segment_numbers(tmp_path / "log") == [5]
    with pytest.raises(FileExistsError):
        SegmentWriter(tmp_path / "log", 5)  # a segment is never written twice
    writer.close()
    assert read_all(tmp_path / "log")[0] == [b"bc"]
    assert segment_numbers(tmp_path / "nothing") == []


def test_a_failed_write_leaves_no_partial_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = SegmentWriter(tmp_path, 0)
    writer.append(b"kept")
    real_writev = os.writev

    def half_then_full_disk(fd: int, buffers: list[memoryview]) -> int:
        real_writev(fd, [buffers[0][:5]])  # part of the header reaches the file
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "writev", half_then_full_disk)
    with pytest.raises(OSError, match="No space"):
        writer.append(b"lost")
    monkeypatch.setattr(os, "writev", real_writev)
    writer.append(b"next")
    writer.close()
    got, reader = read_all(tmp_path)
    assert got == [b"kept", b"next"] and reader.torn == []


# ----------------------------------------------------------------- restore: snapshot + log


def frame(t: int) -> bytes:
    return compress(np.full((64, 64), t % 256, np.uint8), "zstd")


def chunk(seq: int, steps: int = 4) -> Chunk:
    """Steps ``seq*steps ...`` of one episode; reward ``t`` and frame value ``t`` at step t."""
    first = seq * steps
    context = min(first, 3) + 1
    frames = [frame(t) for t in range(first - context + 1, first + steps + 1)]
    fields: dict[str, Any] = {
        "actor": 0, "seq": seq, "robot": 0, "episode": 0, "first_step": first,
        "top": frames, "fpv": frames, "actions": np.zeros(steps, np.uint8),
        "rewards": np.arange(first, first + steps, dtype=np.float32),
        "terminal": np.zeros(steps, bool),
    }  # fmt: skip
    return Chunk(**fields)


def contents(store: FrameStore) -> dict[int, tuple[float, list[int]]]:
    """Each stored id's reward and the values of its s and s' frames."""
    sample = store.gather(np.arange(store.size))
    frames = [int(decompress(b, codec="zstd")[0, 0]) for b in sample.top]
    return {
        int(tid): (float(r), [frames[k] for k in row])
        for tid, r, row in zip(sample.ids, sample.rewards, sample.index, strict=True)
    }


class Run:
    """One replay's durability over a run folder, inserting as the node does."""

    def __init__(self, root: Path, capacity: int = 64, **replay: Any) -> None:
        self.config = Config(
            run=RunConfig(name="t", root_dir=str(root)),
            replay=ReplayConfig(capacity_transitions=capacity, min_size_transitions=1, **replay),
        )
        self.paths = RunPaths.of(self.config.run)
        self.durability = Durability(self.config, self.paths)
        restored = self.durability.restore()
        self.store, self.sampler = restored.store, restored.sampler

    def insert(self, c: Chunk) -> list[int] | None:
        self.durability.append(encode(c))
        return store_chunk(self.store, self.sampler, c)

    def snapshot(self) -> None:
        self.durability.write(self.durability.freeze(self.store, self.sampler, 0))


def test_restore_is_the_snapshot_then_the_log_after_it(tmp_path: Path) -> None:
    run = Run(tmp_path, capacity=40)
    for seq in range(6):
        run.insert(chunk(seq))
    run.snapshot()  # holds seqs 0-5; the log goes on in a new segment
    assert segment_numbers(run.paths.replay_log) == [1]
    for seq in [6, 7, 3, 8, 9, 10, 11]:  # 3: a resend, a duplicate; 11 evicts the oldest
        run.insert(chunk(seq))
    expected = contents(run.store)
    assert run.store.inserted == 48 and run.store.size == 40
    # killed here: nothing closed, nothing synced
    back = Run(tmp_path, capacity=40)
    assert contents(back.store) == expected and back.store.inserted == 48
    assert back.insert(chunk(5)) is None  # the duplicate filter came back from the log
    assert back.insert(chunk(12)) == [48, 49, 50, 51]  # and the stream continues
    assert segment_numbers(back.paths.replay_log) == [1, 2]  # a new segment for the new start


def test_a_compaction_cut_short_replays_nothing_twice(tmp_path: Path) -> None:
    run = Run(tmp_path)
    for seq in range(4):
        run.insert(chunk(seq))
    saved = tmp_path / "segment-0"
    shutil.copy(segment_path(run.paths.replay_log, 0), saved)
    run.snapshot()
    run.insert(chunk(4))
    expected = contents(run.store)
    shutil.copy(saved, segment_path(run.paths.replay_log, 0))  # killed before the delete
    back = Run(tmp_path)
    assert contents(back.store) == expected and back.store.inserted == 20
    assert 0 not in segment_numbers(back.paths.replay_log)  # deleted now


def test_a_snapshot_write_cut_short_keeps_the_previous_one_and_its_log(tmp_path: Path) -> None:
    run = Run(tmp_path)
    for seq in range(3):
        run.insert(chunk(seq))
    run.snapshot()
    for seq in range(3, 6):
        run.insert(chunk(seq))
    expected = contents(run.store)
    run.durability.freeze(run.store, run.sampler, 0)  # killed while writing the file:
    tmp = run.paths.replay_snapshot.with_name("replay.snap.tmp")
    tmp.write_bytes(run.paths.replay_snapshot.read_bytes()[:1000])
    back = Run(tmp_path)
    assert contents(back.store) == expected and back.store.inserted == 24


def test_a_torn_tail_is_dropped_and_later_segments_still_replay(tmp_path: Path) -> None:
    run = Run(tmp_path)
    for seq in range(3):
        run.insert(chunk(seq))
    path = segment_path(run.paths.replay_log, 0)
    os.truncate(path, path.stat().st_size - 10)  # the kill cut chunk 2's record
    back = Run(tmp_path)
    assert back.store.inserted == 8
    assert back.insert(chunk(2)) == list(range(8, 12))  # never acknowledged: sent again
    again = Run(tmp_path)  # segment 0 (torn tail) and then segment 1
    assert contents(again.store) == contents(back.store)


def test_a_corrupt_log_stops_the_start_unless_started_empty(tmp_path: Path) -> None:
    run = Run(tmp_path)
    for seq in range(3):
        run.insert(chunk(seq))
    path = segment_path(run.paths.replay_log, 0)
    raw = bytearray(path.read_bytes())
    raw[SEGMENT_HEADER.size + RECORD_HEADER + 3] ^= 0xFF  # the first record
    path.write_bytes(bytes(raw))
    with pytest.raises(LogError, match=rf"{path}: record at offset {SEGMENT_HEADER.size}"):
        Run(tmp_path)
    durability = Durability(run.config, run.paths)
    assert durability.restore(start_empty=True).store.size == 0
    (aside,) = run.paths.replay_damaged.iterdir()
    assert (aside / "replay" / path.name).read_bytes() == bytes(raw)  # kept as it was
    assert segment_numbers(run.paths.replay_log) == [0]  # a fresh log


def test_with_the_log_off_a_snapshot_still_compacts_the_old_log(tmp_path: Path) -> None:
    run = Run(tmp_path)
    for seq in range(2):
        run.insert(chunk(seq))
    off = Run(tmp_path, log_enabled=False)
    assert off.store.inserted == 8 and off.durability.log is None
    off.insert(chunk(2))  # not logged
    off.snapshot()
    assert segment_numbers(run.paths.replay_log) == []
    assert Run(tmp_path).store.inserted == 12


def test_a_state_copied_into_buffers_equals_a_plain_copy_and_stays_apart(tmp_path: Path) -> None:
    run = Run(tmp_path)
    for seq in range(3):
        run.insert(chunk(seq))
    into = run.store.state_buffers()  # made outside the lock, before the copy
    state = run.store.state(into)
    plain = run.store.state()
    assert state.refs is into["refs"] and state.ids is into["ids"]
    for name in ("refs", "actions", "rewards", "terminal", "ids", "next_ids", "versions"):
        assert np.array_equal(getattr(state, name), getattr(plain, name)), name
    assert (state.top, state.count, state.seen) == (plain.top, plain.count, plain.seen)
    run.insert(chunk(3))  # the store goes on; the copy does not move
    assert np.array_equal(state.ids, plain.ids) and state.size == 12 != run.store.size
