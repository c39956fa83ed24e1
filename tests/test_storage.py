"""The frame-once store, checked by value: frame i is filled with the value i."""

from __future__ import annotations

import numpy as np
import pytest

from common.batch import split, to_batch
from common.codec import compress, decompress
from common.transition import RobotStep
from services.replay.sampler import UniformSampler, draw
from services.replay.storage import FrameStore


def blob(i: int) -> bytes:
    return compress(np.full((64, 64), i % 256, dtype=np.uint8), "lz4")


def value(b: bytes) -> int:
    return int(decompress(b, codec="lz4")[0, 0])


def step(
    i: int, action: int = 0, reward: float = 0.0, terminal: bool = False, truncated: bool = False
) -> RobotStep:
    """A step to frames of values i (top) and i + 100 (first-person)."""
    return RobotStep(0, blob(i), blob(i + 100), action, reward, terminal, truncated)


def stacks(store: FrameStore, pos: int) -> tuple[list[int], list[int]]:
    """Frame values of s and s' of the transition at ring position ``pos``."""
    sample = store.gather(np.array([pos]))
    s = [value(sample.top[k]) for k in sample.index[0, :-1]]
    s2 = [value(sample.top[k]) for k in sample.index[0, 1:]]
    return s, s2


def play(
    store: FrameStore, key: object, first: int, steps: int, terminal_at_end: bool = True
) -> None:
    """An episode whose frames are first, first+1, ..., first+steps."""
    store.begin_episode(key, blob(first), blob(first + 100))
    for k in range(1, steps + 1):
        end = terminal_at_end and k == steps
        store.append(key, step(first + k, k % 3, float(first + k), terminal=end))


def test_stacks_repeat_the_first_frame_and_share_frames() -> None:
    store = FrameStore(capacity=100)
    play(store, "a", 10, 6)
    assert [stacks(store, p) for p in range(3)] == [
        ([10, 10, 10, 10], [10, 10, 10, 11]),
        ([10, 10, 10, 11], [10, 10, 11, 12]),
        ([10, 10, 11, 12], [10, 11, 12, 13]),
    ]
    assert stacks(store, 5) == ([12, 13, 14, 15], [13, 14, 15, 16])
    assert store.terminal[:6].tolist() == [False] * 5 + [True]
    assert store.rewards[:6].tolist() == [11.0, 12.0, 13.0, 14.0, 15.0, 16.0]
    assert store.frames_held == 7  # each frame once


def test_episode_boundaries_and_interleaved_streams() -> None:
    store = FrameStore(capacity=100)
    store.begin_episode(0, blob(0), blob(100))
    store.begin_episode(1, blob(50), blob(150))
    for k in range(1, 4):
        store.append(0, step(k))
        store.append(1, step(50 + k, terminal=k == 3))
    play(store, 1, 60, 2)  # robot 1's next episode starts clean
    # appends alternate robot 0, robot 1: position 3 is robot 1's second step, 4 robot 0's third
    assert stacks(store, 3) == ([50, 50, 50, 51], [50, 50, 51, 52])
    assert stacks(store, 4) == ([0, 0, 1, 2], [0, 1, 2, 3])
    assert store.terminal[5] and not store.terminal[4]
    assert stacks(store, 6) == ([60, 60, 60, 60], [60, 60, 60, 61])
    sample = store.gather(np.array([6]))
    assert [value(sample.fpv[k]) for k in sample.index[0]] == [160, 160, 160, 160, 161]


def test_truncation_ends_the_episode_but_bootstraps() -> None:
    store = FrameStore(capacity=10)
    store.begin_episode("a", blob(1), blob(2))
    store.append("a", RobotStep(0, blob(3), blob(4), 0, 1.0, truncated=True))
    assert not store.terminal[0]
    with pytest.raises(KeyError, match="no open episode"):
        store.append("a", RobotStep(0, blob(5), blob(6), 0, 1.0))


def test_wrap_around_evicts_oldest_and_frees_frames() -> None:
    store = FrameStore(capacity=8)
    for e in range(5):
        play(store, "r", 10 * e, 4)  # 5 episodes x 4 transitions = 20 inserted, 8 kept
    assert store.size == 8 and store.inserted == 20
    assert sorted(store.ids.tolist()) == list(range(12, 20))
    # the 8 newest transitions are episodes 3 and 4 exactly: 2 x 5 frames held, no more
    assert store.frames_held == 10
    assert store.frame_bytes == sum(
        len(blob(v)) + len(blob(v + 100)) for v in [*range(30, 35), *range(40, 45)]
    )
    by_id = {int(store.ids[p]): p for p in range(8)}
    assert stacks(store, by_id[12]) == ([30, 30, 30, 30], [30, 30, 30, 31])
    assert stacks(store, by_id[19]) == ([40, 41, 42, 43], [41, 42, 43, 44])


def test_eviction_in_the_middle_of_an_open_episode_keeps_its_window() -> None:
    store = FrameStore(capacity=3)
    store.begin_episode("r", blob(0), blob(100))
    for k in range(1, 8):
        store.append("r", step(k))
    positions = {int(store.ids[p]): p for p in range(3)}
    assert stacks(store, positions[6]) == ([3, 4, 5, 6], [4, 5, 6, 7])
    assert stacks(store, positions[4]) == ([1, 2, 3, 4], [2, 3, 4, 5])
    assert store.frames_held == 7  # frames 1..7: what the three transitions reference


def test_sample_and_decode_build_the_right_tensors() -> None:
    store = FrameStore(capacity=50)
    play(store, "a", 0, 10)
    play(store, "b", 30, 10)
    rng = np.random.default_rng(0)
    sample, _ = draw(store, UniformSampler(), rng, 64, n_step=1, gamma=0.9)
    assert len(sample.top) == len(set(sample.top)) <= 22  # each frame once in a sample
    batch = to_batch(sample, 0.9, 64, "lz4")
    assert batch.top.shape == batch.next_fpv.shape == (64, 4, 64, 64)
    for row in range(64):
        tid = int(batch.ids[row])
        first, k = (0, tid + 1) if tid < 10 else (30, tid - 9)
        expected = [first + max(j, 0) for j in range(k - 4, k)]
        assert batch.top[row, :, 0, 0].tolist() == expected
        assert batch.next_top[row, :, 0, 0].tolist() == [*expected[1:], first + k]
        assert batch.next_fpv[row, -1, 5, 5].item() == first + k + 100
        assert batch.rewards[row].item() == first + k
        assert batch.discounts[row].item() == pytest.approx(0.0 if k == 10 else 0.9)
    assert set(batch.ids.tolist()) <= set(range(20))


def test_appends_leave_versions_unknown_and_batches_carry_them_on_the_host() -> None:
    store = FrameStore(capacity=10)
    play(store, "a", 0, 4)  # the local trainer's path: its policy is the learner itself
    assert store.versions.tolist() == [-1] * 10
    store.begin_episode("b", blob(50), blob(150))
    store.append("b", step(51), version=4)
    batch = to_batch(store.gather(np.array([4, 0])), 0.9, 64, "lz4")
    assert isinstance(batch.versions, np.ndarray) and batch.versions.tolist() == [4, -1]
    assert [b.versions.tolist() for b in split(batch, 1)] == [[4], [-1]]
    assert batch.to("cpu").versions is batch.versions  # not a tensor, never moved


def test_bad_use() -> None:
    with pytest.raises(ValueError, match="empty"):
        draw(FrameStore(4), UniformSampler(), np.random.default_rng(0), 2, n_step=1, gamma=0.9)
    with pytest.raises(ValueError):
        FrameStore(0)


def test_state_and_restore_carry_everything_and_copy() -> None:
    store = FrameStore(capacity=5)
    play(store, "a", 0, 3)
    play(store, ("b", 1), 20, 4, terminal_at_end=False)  # 7 inserted, 5 kept, "b" still open
    state = store.state()
    held = (store.size, store.inserted, store.frames_held, store.frame_bytes)
    assert held[:3] == (5, 7, 9)  # ids 2..6: episode "a"'s last step keeps its 4 frames
    store.append(("b", 1), step(25))  # changes the store, not the state
    back = FrameStore(capacity=5)
    back.restore(state)
    assert (back.size, back.inserted, back.frames_held, back.frame_bytes) == held
    assert [stacks(back, p) for p in (3, 4)] == [
        ([20, 20, 20, 20], [20, 20, 20, 21]),
        ([20, 20, 20, 21], [20, 20, 21, 22]),
    ]
    assert back.append(("b", 1), step(25)) == 7  # the open episode continues
    assert stacks(back, 2) == ([21, 22, 23, 24], [22, 23, 24, 25])
    with pytest.raises(ValueError, match="capacity 5, frame_stack 4"):
        FrameStore(capacity=6).restore(state)
