"""Frame stacks checked by value: frame i is filled with the value i."""

from __future__ import annotations

import numpy as np
import pytest

from common.framestack import FrameStack, stack_positions


def frame(i: int) -> np.ndarray:
    return np.full((64, 64), i, dtype=np.uint8)


def test_reset_repeats_the_first_frame() -> None:
    s = FrameStack(4).reset(frame(7))
    assert s.shape == (4, 64, 64) and s.dtype == np.uint8
    assert [int(f[0, 0]) for f in s] == [7, 7, 7, 7]


def test_push_drops_the_oldest() -> None:
    stack = FrameStack(4)
    stack.reset(frame(1))
    seen = [[int(f[0, 0]) for f in stack.push(frame(i))] for i in range(2, 7)]
    assert seen == [[1, 1, 1, 2], [1, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5], [3, 4, 5, 6]]


def test_returned_stacks_are_copies() -> None:
    stack = FrameStack(4)
    first = stack.reset(frame(1))
    stack.push(frame(2))
    assert int(first[-1, 0, 0]) == 1


def test_live_stack_matches_positions_rule() -> None:
    stack = FrameStack(4)
    states = [stack.reset(frame(0))] + [stack.push(frame(i)) for i in range(1, 9)]
    for step, state in enumerate(states):
        assert [int(f[0, 0]) for f in state] == stack_positions(step, 4)


def test_errors() -> None:
    with pytest.raises(RuntimeError, match="before reset"):
        FrameStack(4).push(frame(0))
    stack = FrameStack(4)
    stack.reset(frame(0))
    with pytest.raises(ValueError, match="shape"):
        stack.push(np.zeros((32, 32), np.uint8))
    with pytest.raises(ValueError):
        stack_positions(-1, 4)
