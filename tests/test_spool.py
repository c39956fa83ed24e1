"""The actor's write-ahead spool: what was never marked done comes back, a torn tail is
ignored, and an empty spool is truncated."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.wire import Chunk
from services.actor.spool import Spool, recover


def chunk(seq: int, steps: int = 3) -> Chunk:
    frames = [bytes([seq % 256]) * 40] * (steps + 1)
    return Chunk(
        actor=1, seq=seq, robot=0, episode=0, first_step=0, top=frames, fpv=frames,
        actions=np.zeros(steps, np.uint8), rewards=np.full(steps, 0.5, np.float32),
        terminal=np.zeros(steps, bool),
    )  # fmt: skip


def seqs(chunks: list[Chunk]) -> list[int]:
    return [c.seq for c in chunks]


def test_chunks_never_marked_done_are_recovered_in_order(tmp_path: Path) -> None:
    path = tmp_path / "actor-1.spool"
    spool = Spool(path)
    for seq in range(5):
        spool.add(chunk(seq))
    spool.done(chunk(1))
    spool.done(chunk(3))
    assert len(spool) == 3
    # no close: as after SIGKILL, what was written is in the file
    back = recover(path)
    assert seqs(back) == [0, 2, 4]
    assert np.array_equal(back[0].rewards, chunk(0).rewards) and back[2].top == chunk(4).top
    again = Spool(path, back)  # the next start: recovered chunks stay pending until done
    for c in back:
        again.done(c)
    assert recover(path) == [] and path.stat().st_size == 0
    again.close()


def test_a_torn_last_record_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / "actor-1.spool"
    spool = Spool(path)
    spool.add(chunk(0))
    spool.add(chunk(1))
    spool.close()
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # killed mid-write of the second chunk
    assert seqs(recover(path)) == [0]
    flipped = bytearray(data)
    flipped[-3] ^= 0xFF  # a corrupt last record fails its checksum
    path.write_bytes(bytes(flipped))
    assert seqs(recover(path)) == [0]


def test_an_empty_spool_starts_afresh_and_a_missing_one_is_empty(tmp_path: Path) -> None:
    path = tmp_path / "actor-1.spool"
    assert recover(path) == []
    spool = Spool(path)
    spool.add(chunk(7))
    assert path.stat().st_size > 0
    spool.done(chunk(7))
    assert path.stat().st_size == 0
    spool.add(chunk(8))
    spool.close()
    assert seqs(recover(path)) == [8]
