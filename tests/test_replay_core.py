"""Replay internals without sockets: chunks and duplicates, samplers, snapshots, idle streams."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.codec import compress, decompress
from common.config import ReplayConfig
from common.wire import Chunk, Sample
from services.replay import snapshot
from services.replay.sampler import (
    PrioritizedSampler,
    SamplerState,
    SumTree,
    UniformSampler,
    draw,
    importance_weights,
    make_sampler,
)
from services.replay.snapshot import SnapshotError
from services.replay.storage import RING_ARRAYS, FrameStore
from services.replay.streams import CHECK_S, IdleStreams


def blob(i: int) -> bytes:
    return compress(np.full((64, 64), i % 256, dtype=np.uint8), "lz4")


def value(b: bytes) -> int:
    return int(decompress(b, codec="lz4")[0, 0])


def chunk(
    seq: int, first_step: int, steps: int, base: int = 0, end: bool = False, **kw: Any
) -> Chunk:
    """Frames carry value base + step; the chunk carries its context frames."""
    context = min(first_step, 3) + 1
    steps_of_frames = range(first_step - context + 1, first_step + steps + 1)
    terminal = np.zeros(steps, dtype=bool)
    terminal[-1] = end
    fields: dict[str, Any] = {
        "actor": 0, "seq": seq, "robot": 0, "episode": 0, "first_step": first_step,
        "top": [blob(base + s) for s in steps_of_frames],
        "fpv": [blob(base + s + 100) for s in steps_of_frames],
        "actions": np.zeros(steps, np.uint8),
        "rewards": np.arange(steps, dtype=np.float32) + first_step,
        "terminal": terminal,
    }  # fmt: skip
    return Chunk(**(fields | kw))


def versions_of(sample: Sample) -> list[int]:
    assert sample.versions is not None, "a sample from the store carries its rows' versions"
    return [int(v) for v in sample.versions]


def stacks_by_id(store: FrameStore) -> dict[int, tuple[list[int], list[int]]]:
    sample = store.gather(np.arange(store.size))
    out = {}
    for row, tid in enumerate(sample.ids.tolist()):
        vals = [value(sample.top[k]) for k in sample.index[row]]
        out[tid] = (vals[:-1], vals[1:])
    return out


def test_consecutive_chunks_store_each_frame_once() -> None:
    store = FrameStore(100)
    assert store.insert_chunk(chunk(0, 0, 3)) == [0, 1, 2]
    assert store.insert_chunk(chunk(1, 3, 3, end=True)) == [3, 4, 5]
    assert store.frames_held == 7  # frames 0..6, the second chunk's context reused
    got = stacks_by_id(store)
    assert got[0] == ([0, 0, 0, 0], [0, 0, 0, 1])
    assert got[3] == ([0, 1, 2, 3], [1, 2, 3, 4])
    assert got[5] == ([2, 3, 4, 5], [3, 4, 5, 6]) and store.terminal[5]


def test_a_chunk_after_a_gap_opens_from_its_context() -> None:
    store = FrameStore(100)
    store.insert_chunk(chunk(0, 0, 3))
    store.insert_chunk(chunk(2, 10, 2))  # seq 1 (steps 3..9) never arrived
    got = stacks_by_id(store)
    assert got[3] == ([7, 8, 9, 10], [8, 9, 10, 11])
    assert store.insert_chunk(chunk(1, 3, 7)) is not None  # late arrival: stored, self-contained
    assert stacks_by_id(store)[5] == ([0, 1, 2, 3], [1, 2, 3, 4])


def test_duplicates_are_stored_once_per_actor_incarnation() -> None:
    store = FrameStore(100)
    assert store.insert_chunk(chunk(5, 0, 2)) == [0, 1]
    assert store.insert_chunk(chunk(5, 0, 2)) is None
    assert store.insert_chunk(chunk(5, 0, 2, actor=1)) == [2, 3]  # another actor's seq 5
    assert store.insert_chunk(chunk(5, 0, 2, incarnation=9)) == [4, 5]  # another process's
    assert store.size == 6


def test_two_robots_of_one_actor_are_separate_streams() -> None:
    store = FrameStore(100)
    store.insert_chunk(chunk(0, 0, 2, base=0, robot=0))
    store.insert_chunk(chunk(1, 0, 2, base=50, robot=1))
    store.insert_chunk(chunk(2, 2, 1, base=0, robot=0))
    assert stacks_by_id(store)[4] == ([0, 0, 1, 2], [0, 1, 2, 3])


def test_position_of_ids_and_eviction() -> None:
    store = FrameStore(4)
    store.insert_chunk(chunk(0, 0, 6))
    assert store.position(5) == 1 and store.position(1) is None and store.position(-1) is None


def test_sum_tree_sums_and_finds() -> None:
    tree = SumTree(5)
    tree.set(np.arange(5), np.array([1.0, 2.0, 3.0, 4.0, 0.0]))
    assert tree.total == 10.0
    assert tree.find(np.array([0.0, 0.99, 1.0, 2.99, 3.0, 5.99, 6.0, 9.99])).tolist() == [
        0,
        0,
        1,
        1,
        2,
        2,
        3,
        3,
    ]
    tree.set(np.array([1, 1]), np.array([5.0, 7.0]))  # the last value wins
    assert tree.total == 15.0 and tree.get(np.array([1])).tolist() == [7.0]


def test_prioritized_frequencies_follow_priorities() -> None:
    sampler = PrioritizedSampler(capacity=4, alpha=1.0, beta=1.0, eps=0.0)
    for pos in range(4):
        sampler.insert(pos)
    sampler.update(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0], np.float32))
    rng = np.random.default_rng(0)
    counts = np.zeros(4)
    for _ in range(500):
        positions, weights = sampler.sample(rng, 32, size=4)
        counts += np.bincount(positions, minlength=4)
    assert (counts / counts.sum()).tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4], abs=0.01)
    _, weights = sampler.sample(rng, 4, size=4)
    assert weights.max() == pytest.approx(1.0)
    sampler.insert(0)  # a new transition gets the largest priority so far
    assert sampler.tree.get(np.array([0])).tolist() == [4.0]


def test_uniform_sampler_and_weights() -> None:
    positions, weights = UniformSampler().sample(np.random.default_rng(0), 1000, size=7)
    assert positions.min() == 0 and positions.max() == 6 and np.all(weights == 1.0)
    w = importance_weights(np.array([0.5, 0.25, 0.25]), size=4, beta=1.0)
    assert w.tolist() == pytest.approx([0.5, 1.0, 1.0])  # (4 P) ** -1 over its maximum


def test_each_transition_keeps_its_chunks_weights_version() -> None:
    store = FrameStore(6)
    store.insert_chunk(chunk(0, 0, 4, weights_version=3))
    store.insert_chunk(chunk(1, 4, 4, weights_version=5))  # wraps: ids 0 and 1 evicted
    version_of = {int(store.ids[p]): int(store.versions[p]) for p in range(6)}
    assert version_of == {2: 3, 3: 3, 4: 5, 5: 5, 6: 5, 7: 5}
    assert versions_of(store.gather(np.array([1, 2, 3]))) == [5, 3, 3]  # ids 7, 2, 3
    # an n-step row (ids 3, 4, 5) carries the version of its first transition
    assert versions_of(store.gather_n_step(np.array([3, 4]), 3, 0.9)) == [3, 5]
    sample, positions = draw(store, UniformSampler(), np.random.default_rng(0), 32, 1, 0.9)
    assert versions_of(sample) == store.versions[positions].tolist()
    store.insert_chunk(chunk(2, 8, 4))  # no weights yet: -1; evicts ids 2..5 first in, first out
    version_of = {int(store.ids[p]): int(store.versions[p]) for p in range(6)}
    assert version_of == {6: 5, 7: 5, 8: -1, 9: -1, 10: -1, 11: -1}


def test_snapshot_round_trip(tmp_path: Path) -> None:
    store = FrameStore(6)
    store.insert_chunk(chunk(0, 0, 4, weights_version=1))
    store.insert_chunk(chunk(1, 4, 4, weights_version=2))  # wraps: 8 in, 6 kept, episode open
    path = tmp_path / "replay.snap"
    sampler = PrioritizedSampler(capacity=6, alpha=1.0, eps=0.0)
    for pos in range(6):
        sampler.insert(pos)
    sampler.update(np.arange(6), np.arange(6, dtype=np.float32) + 1)
    priorities = sampler.state().tree
    assert priorities is not None
    snapshot.write(path, store, sampler, {"sampled": np.array([7])})
    back, saved, extra = snapshot.read(path, capacity=6)
    assert stacks_by_id(back) == stacks_by_id(store)
    assert (back.size, back.inserted, back.frames_held, back.frame_bytes) == (
        store.size, store.inserted, store.frames_held, store.frame_bytes
    )  # fmt: skip
    assert back.versions.tolist() == store.versions.tolist() == [2, 2, 1, 1, 2, 2]
    assert saved.tree is not None and saved.tree.tolist() == priorities.tolist()
    assert saved.max_priority == 6.0
    assert list(extra) == ["sampled"] and extra["sampled"].tolist() == [7]
    assert back.insert_chunk(chunk(1, 4, 4)) is None  # the duplicate filter came back too
    assert back.insert_chunk(chunk(2, 8, 1)) == [8]  # and the open stream continues
    assert stacks_by_id(back)[8] == ([5, 6, 7, 8], [6, 7, 8, 9])


def test_a_snapshot_without_versions_restores_them_as_unknown(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = FrameStore(6)
    store.insert_chunk(chunk(0, 0, 4, weights_version=9))
    path = tmp_path / "old.snap"
    with monkeypatch.context() as m:  # written as before the store kept versions
        m.setattr(snapshot, "RING_ARRAYS", tuple(a for a in RING_ARRAYS if a != "versions"))
        snapshot.write(path, store)
    assert b'"versions"' not in path.read_bytes()
    back, _, _ = snapshot.read(path, capacity=6)
    assert back.versions.tolist() == [-1] * 6
    assert stacks_by_id(back) == stacks_by_id(store)
    assert back.insert_chunk(chunk(1, 4, 1, weights_version=10)) == [4]
    assert back.versions.tolist() == [-1, -1, -1, -1, 10, -1]


def test_bad_snapshots_are_clear_errors_and_kept(tmp_path: Path) -> None:
    store = FrameStore(6)
    store.insert_chunk(chunk(0, 0, 4))
    path = tmp_path / "replay.snap"
    snapshot.write(path, store)
    raw = bytearray(path.read_bytes())
    raw[-10] ^= 0xFF
    bad = tmp_path / "bad.snap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(SnapshotError, match=r"bad\.snap: checksum mismatch"):
        snapshot.read(bad)
    assert bad.exists()
    junk = tmp_path / "junk.snap"
    junk.write_bytes(b"hello world")
    with pytest.raises(SnapshotError, match="not a tfdueling replay snapshot"):
        snapshot.read(junk)
    with pytest.raises(SnapshotError, match="capacity 6 != configured 10"):
        snapshot.read(path, capacity=10)
    with pytest.raises(SnapshotError, match="cannot read"):
        snapshot.read(tmp_path / "missing.snap")


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_n_step_samples_match_the_pure_returns(n: int) -> None:
    from common.batch import to_batch
    from tests.test_losses import n_step_returns

    store = FrameStore(100)
    store.insert_chunk(chunk(0, 0, 4))
    store.insert_chunk(chunk(1, 4, 4, end=True))  # 8 steps, terminal at the end, two chunks
    store.insert_chunk(chunk(0, 0, 6, actor=1, base=50, truncated=True))  # truncated: bootstraps
    gamma = 0.9
    sample = store.gather_n_step(np.arange(14), n, gamma)
    batch = to_batch(sample, gamma, 64, "lz4")
    for steps, ids, terminal_end, base in ((8, range(8), True, 0), (6, range(8, 14), False, 50)):
        rewards = store.rewards[list(ids)]
        terminated = np.zeros(steps, dtype=bool)
        terminated[-1] = terminal_end
        returns, discounts, nxt = n_step_returns(rewards, terminated, gamma, n)
        rows = list(ids)
        assert batch.rewards[rows].numpy() == pytest.approx(returns.astype(np.float32))
        assert batch.discounts[rows].numpy() == pytest.approx(discounts.astype(np.float32))
        for row, t in zip(rows, range(steps), strict=True):
            expected_next = [base + max(j, 0) for j in range(int(nxt[t]) - 3, int(nxt[t]) + 1)]
            assert batch.next_top[row, :, 0, 0].tolist() == expected_next


def test_snapshot_of_an_empty_store(tmp_path: Path) -> None:
    path = tmp_path / "empty.snap"
    snapshot.write(path, FrameStore(8))
    back, sampler, _ = snapshot.read(path, capacity=8, frame_stack=4)
    assert sampler == SamplerState()  # written without a sampler
    assert back.size == 0 and back.frames_held == 0
    assert back.insert_chunk(chunk(0, 0, 2)) == [0, 1]


def test_a_tampered_header_fails_the_checksum(tmp_path: Path) -> None:
    store = FrameStore(6)
    store.insert_chunk(chunk(0, 0, 4))
    path = tmp_path / "s.snap"
    snapshot.write(path, store)
    raw = path.read_bytes()
    bad = tmp_path / "bad.snap"
    bad.write_bytes(raw.replace(b'"size": 4', b'"size": 6', 1))
    with pytest.raises(SnapshotError, match="checksum mismatch"):
        snapshot.read(bad)
    with pytest.raises(SnapshotError, match="frame stack 4 != configured 6"):
        snapshot.read(path, frame_stack=6)


def test_non_finite_td_errors_do_not_poison_the_tree() -> None:
    sampler = PrioritizedSampler(capacity=4, alpha=1.0, eps=0.5)
    for pos in range(4):
        sampler.insert(pos)
    sampler.update(np.arange(4), np.array([np.nan, np.inf, -np.inf, 2.0], np.float32))
    assert np.isfinite(sampler.tree.total) and sampler.max_priority == 2.5
    _, weights = sampler.sample(np.random.default_rng(0), 8, size=4)
    assert np.isfinite(weights).all()


def test_a_stream_opens_from_at_most_frame_stack_frames() -> None:
    store = FrameStore(10)
    with pytest.raises(ValueError, match="1 to 4 frames"):
        store._begin_from("k", [blob(0)] * 5, [blob(0)] * 5)


def test_a_prioritized_sampler_restores_its_tree_and_maximum() -> None:
    sampler = PrioritizedSampler(capacity=4, alpha=1.0, eps=0.0)
    for pos in range(3):
        sampler.insert(pos)
    sampler.update(np.arange(3), np.array([1.0, 5.0, 2.0], np.float32))
    state = sampler.state()
    sampler.update(np.arange(3), np.zeros(3, np.float32))  # the state is a copy
    back = PrioritizedSampler(capacity=4, alpha=1.0, eps=0.0)
    back.restore(state, size=3)
    assert back.tree.get(np.arange(4)).tolist() == [1.0, 5.0, 2.0, 0.0]
    assert back.max_priority == 5.0 and back.tree.total == 8.0
    back.insert(3)  # a new transition gets the restored maximum
    assert back.tree.get(np.array([3])).tolist() == [5.0]


def test_a_uniform_snapshot_restored_into_a_prioritized_sampler_is_uniform() -> None:
    assert UniformSampler().state() == SamplerState()
    sampler = PrioritizedSampler(capacity=8, alpha=0.6)
    sampler.restore(UniformSampler().state(), size=5)  # 5 stored transitions
    assert sampler.tree.get(np.arange(8)).tolist() == [1.0] * 5 + [0.0] * 3
    assert sampler.max_priority == 1.0 and sampler.tree.total == 5.0
    other = PrioritizedSampler(capacity=16)  # a tree of another size: also equal priorities
    sampler.restore(other.state(), size=2)
    assert sampler.tree.get(np.arange(8)).tolist() == [1.0] * 2 + [0.0] * 6
    UniformSampler().restore(sampler.state(), size=2)  # a uniform replay ignores priorities


def test_make_sampler_builds_the_configured_one() -> None:
    assert isinstance(make_sampler(ReplayConfig()), UniformSampler)
    prioritized = make_sampler(
        ReplayConfig(
            sampler="prioritized",
            capacity_transitions=10,
            min_size_transitions=5,
            priority_alpha=0.5,
        )
    )
    assert isinstance(prioritized, PrioritizedSampler)
    assert prioritized.tree.capacity == 10 and prioritized.alpha == 0.5


def test_draw_puts_the_weights_in_the_sample_and_gathers_n_steps() -> None:
    store = FrameStore(100)
    store.insert_chunk(chunk(0, 0, 8, end=True))
    sampler = PrioritizedSampler(capacity=100, alpha=1.0, beta=1.0, eps=0.0)
    for pos in range(8):
        sampler.insert(pos)
    sampler.update(np.arange(8), np.arange(8, dtype=np.float32) + 1)
    one, positions = draw(store, sampler, np.random.default_rng(0), 16, n_step=1, gamma=0.9)
    _, weights = sampler.sample(np.random.default_rng(0), 16, size=8)
    assert one.weights is not None and one.weights.tolist() == weights.tolist()
    assert one.ids.tolist() == positions.tolist() and one.next_index is None
    three, positions = draw(store, sampler, np.random.default_rng(0), 16, n_step=3, gamma=0.9)
    expected = store.gather_n_step(positions, 3, 0.9)
    assert three.rewards.tolist() == expected.rewards.tolist()
    assert three.discounts is not None and expected.discounts is not None
    assert three.discounts.tolist() == expected.discounts.tolist()
    assert three.weights is not None and three.weights.tolist() == weights.tolist()


def test_snapshot_extra_names_cannot_shadow_the_samplers(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sampler's names"):
        snapshot.write(tmp_path / "s.snap", FrameStore(4), extra={"tree": np.zeros(2)})
    assert not (tmp_path / "s.snap").exists()


def test_idle_streams_are_those_without_a_chunk_for_idle_s_looked_at_once_per_check() -> None:
    streams = IdleStreams(idle_s=10.0, open_keys=["restored"], now=0.0)
    streams.seen("a", now=5.0)
    assert streams.due(now=5.0)
    assert streams.idle(now=5.0) == []
    assert not streams.due(now=5.0 + CHECK_S / 2)  # looked at 5.0: not again before CHECK_S
    assert streams.due(now=10.5)
    assert streams.idle(now=10.5) == ["restored"]  # open at the start, idle since then
    streams.seen("a", now=12.0)  # a chunk keeps a stream open
    assert streams.idle(now=21.0) == []
    assert streams.idle(now=22.5) == ["a"]
    assert streams.idle(now=40.0) == []  # closed streams are forgotten


def test_idle_streams_look_at_least_twice_per_idle_s() -> None:
    streams = IdleStreams(idle_s=0.5, open_keys=[], now=0.0)
    assert streams.due(now=0.0)
    assert not streams.due(now=0.2)
    assert streams.due(now=0.25)  # min(CHECK_S, idle_s / 2)
