"""Frame stacks of docs/paper.md §3, shared by the actor (live stacks) and the replay/learner side
(stacks rebuilt from stored frames).

The rule, in one place: the state at step ``i`` of an episode is the frames ``i-3 .. i`` (oldest
first); a frame before the episode's first is replaced by the first frame, so at reset the first
frame appears four times (Algorithm 1).

Example::

    stack = FrameStack(frame_stack=4)
    s = stack.reset(first_frame)      # [4, 64, 64] uint8, four copies of first_frame
    s_next = stack.push(next_frame)   # the oldest frame drops out
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

Frame = npt.NDArray[np.uint8]
FRAME_STACK = 4  # frames per state: the paper's, fixed in the config and on the wire


def stack_positions(step: int, frame_stack: int) -> list[int]:
    """Frame positions within an episode that make up the state at ``step`` (0-based).

    >>> stack_positions(0, 4), stack_positions(2, 4), stack_positions(5, 4)
    ([0, 0, 0, 0], [0, 0, 1, 2], [2, 3, 4, 5])
    """
    if step < 0 or frame_stack < 1:
        raise ValueError(
            f"need step >= 0 and frame_stack >= 1, got step={step}, frame_stack={frame_stack}"
        )
    return [max(step - k, 0) for k in range(frame_stack - 1, -1, -1)]


class FrameStack:
    """The last ``frame_stack`` frames of one camera of one robot, oldest first."""

    def __init__(self, frame_stack: int = FRAME_STACK) -> None:
        if frame_stack < 1:
            raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
        self.frame_stack = frame_stack
        self._frames: Frame | None = None

    def reset(self, frame: Frame) -> Frame:
        """Start an episode: the first frame repeated ``frame_stack`` times. Returns a copy."""
        self._frames = np.repeat(np.asarray(frame, dtype=np.uint8)[None], self.frame_stack, axis=0)
        return self._frames.copy()

    def push(self, frame: Frame) -> Frame:
        """Append the newest frame, dropping the oldest. Returns a copy of the stack."""
        if self._frames is None:
            raise RuntimeError("FrameStack.push before reset: call reset(first_frame) first")
        if frame.shape != self._frames.shape[1:]:
            raise ValueError(
                f"frame shape {frame.shape} != stack frame shape {self._frames.shape[1:]}"
            )
        self._frames[:-1] = self._frames[1:]
        self._frames[-1] = frame
        return self._frames.copy()

    @property
    def state(self) -> Frame:
        """The current stack ``[frame_stack, H, W]`` (a copy)."""
        if self._frames is None:
            raise RuntimeError("FrameStack.state before reset")
        return self._frames.copy()


class RobotStacks:
    """Both cameras' stacks of every robot of one env, batched as the policy's input."""

    def __init__(self, agents: list[str], frame_stack: int = FRAME_STACK) -> None:
        self.agents = list(agents)
        self.top = {a: FrameStack(frame_stack) for a in self.agents}
        self.fpv = {a: FrameStack(frame_stack) for a in self.agents}

    def reset(self, obs: Mapping[str, Mapping[str, Frame]]) -> None:
        """Episode start: each robot's first frames repeated."""
        for a in self.agents:
            self.top[a].reset(obs[a]["top"])
            self.fpv[a].reset(obs[a]["fpv"])

    def push(self, obs: Mapping[str, Mapping[str, Frame]]) -> None:
        for a in self.agents:
            self.top[a].push(obs[a]["top"])
            self.fpv[a].push(obs[a]["fpv"])

    def batch(self) -> tuple[Frame, Frame]:
        """``[R, frame_stack, H, W]`` uint8 for the top and the first-person camera."""
        return (
            np.stack([self.top[a].state for a in self.agents]),
            np.stack([self.fpv[a].state for a in self.agents]),
        )
