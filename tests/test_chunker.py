"""Chunks cut from episodes: sizes, context frames, episode ends, and what the store rebuilds."""

from __future__ import annotations

import numpy as np
import pytest

from common.codec import compress, decompress
from common.transition import RobotStep
from common.wire import Chunk, decode, encode
from services.actor.chunker import ChunkBuilder
from services.replay.storage import FrameStore


def blob(i: int) -> bytes:
    return compress(np.full((64, 64), i, dtype=np.uint8), "lz4")


def play(builder: ChunkBuilder, steps: int, base: int = 0, end: str = "terminal") -> list[Chunk]:
    builder.begin(0, 0, blob(base), blob(base))
    out = []
    for t in range(1, steps + 1):
        last = t == steps
        c = builder.step(
            RobotStep(
                0, blob(base + t), blob(base + t), t % 3, float(t),
                terminal=last and end == "terminal", truncated=last and end == "truncated",
            )
        )  # fmt: skip
        if c is not None:
            out.append(decode(encode(c), Chunk))  # also valid on the wire
    return out


def test_chunk_sizes_context_and_names() -> None:
    chunks = play(ChunkBuilder(actor=1, robots=1, chunk_steps=4, incarnation=0xABC), 10)
    assert [c.steps for c in chunks] == [4, 4, 2]
    assert [c.first_step for c in chunks] == [0, 4, 8]
    assert [(c.actor, c.incarnation, c.seq, c.sender) for c in chunks] == [
        (1, 0xABC, 0, 0xABC), (1, 0xABC, 1, 0xABC), (1, 0xABC, 2, 0xABC),
    ]  # fmt: skip
    assert [int(decompress(t, codec="lz4")[0, 0]) for t in chunks[1].top] == [
        1,
        2,
        3,
        4,
        5,
        6,
        7,
        8,
    ]
    assert [int(decompress(t, codec="lz4")[0, 0]) for t in chunks[0].top] == [0, 1, 2, 3, 4]
    assert chunks[-1].terminal.tolist() == [False, True] and not chunks[-1].truncated


def test_truncation_is_not_terminal() -> None:
    chunks = play(ChunkBuilder(0, 1, 8), 3, end="truncated")
    assert len(chunks) == 1 and chunks[0].truncated and not chunks[0].terminal.any()


def test_the_store_rebuilds_the_same_stacks_with_or_without_the_earlier_chunks() -> None:
    chunks = play(ChunkBuilder(0, 1, 5), 12)
    whole, late = FrameStore(100), FrameStore(100)
    for c in chunks:
        whole.insert_chunk(c)
    late.insert_chunk(chunks[-1])  # as after a restart that lost the rest
    assert whole.frames_held == 13  # each frame once
    expected = [[max(t + k, 0) for k in range(-3, 1)] for t in range(10, 12)]
    for store, ids in ((whole, [10, 11]), (late, [0, 1])):
        sample = store.gather(np.array([store.position(i) for i in ids]))
        got = [
            [int(decompress(sample.top[j], codec="lz4")[0, 0]) for j in row[:-1]]
            for row in sample.index
        ]
        assert got == expected


def test_builder_errors() -> None:
    with pytest.raises(RuntimeError, match="before begin"):
        ChunkBuilder(0, 2, 4).step(RobotStep(1, b"x", b"x", 0, 0.0))
    with pytest.raises(ValueError):
        ChunkBuilder(0, 1, 0)
