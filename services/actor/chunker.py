"""Cutting each robot's episode into self-contained :class:`~common.wire.Chunk` messages.

Pure: no sockets, no clocks. Frames arrive compressed, once each. A chunk holds up to
``chunk_steps`` consecutive steps of one robot's episode, is cut early when the episode ends, and
carries the ``min(first_step, frame_stack - 1) + 1`` frames that end at its first observation, so
the replay can rebuild its first stacks whatever it holds. Chunks are named ``(actor,
incarnation, seq)``: ``incarnation`` is the actor process's random id and ``seq`` counts from 0
within it, so names never repeat across restarts and no clock is needed.

Example::

    chunks = ChunkBuilder(actor=3, robots=2, chunk_steps=32, incarnation=secrets.randbits(63))
    chunks.begin(robot, episode, top0, fpv0)
    chunk = chunks.step(RobotStep(robot, top, fpv, action, reward, terminal))  # None or a Chunk

:class:`ChunkSink` feeds a builder from a rollout (:mod:`services.actor.rollout`) and hands each
complete chunk to ``send``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from common.framestack import FRAME_STACK
from common.transition import RobotStep
from common.wire import Chunk, EpisodeEnd

if TYPE_CHECKING:
    from services.actor.rollout import Start, Step


@dataclass
class _Episode:
    episode: int
    first_step: int = 0  # step index of the first pending transition
    frames: list[tuple[bytes, bytes]] = field(default_factory=list)  # context, then pending
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)


class ChunkBuilder:
    """Per-robot episode buffers of one actor."""

    def __init__(self, actor: int, robots: int, chunk_steps: int, incarnation: int = 0) -> None:
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
        self.actor = actor
        self.incarnation = incarnation
        self.chunk_steps = chunk_steps
        self.next_seq = 0
        self._open: list[_Episode | None] = [None] * robots

    def begin(self, robot: int, episode: int, top: bytes, fpv: bytes) -> None:
        """A robot's new episode with its first observation (a running one is dropped)."""
        self._open[robot] = _Episode(episode, frames=[(top, fpv)])

    def step(self, step: RobotStep) -> Chunk | None:
        """Record one step of ``step.robot``; returns a chunk when one is complete."""
        robot = step.robot
        ep = self._open[robot]
        if ep is None:
            raise RuntimeError(f"robot {robot}: step before begin")
        ep.frames.append((step.top, step.fpv))
        ep.actions.append(step.action)
        ep.rewards.append(step.reward)
        if len(ep.actions) < self.chunk_steps and not step.ends_episode:
            return None
        chunk = self._cut(robot, ep, step.terminal, step.truncated)
        if step.ends_episode:
            self._open[robot] = None
        return chunk

    def _cut(self, robot: int, ep: _Episode, terminal: bool, truncated: bool) -> Chunk:
        steps = len(ep.actions)
        context = min(ep.first_step, FRAME_STACK - 1) + 1
        frames = ep.frames[-(context + steps) :]
        done = np.zeros(steps, dtype=bool)
        done[-1] = terminal
        chunk = Chunk(
            actor=self.actor, seq=self.next_seq, robot=robot, episode=ep.episode,
            first_step=ep.first_step, top=[t for t, _ in frames], fpv=[f for _, f in frames],
            actions=np.asarray(ep.actions, dtype=np.uint8),
            rewards=np.asarray(ep.rewards, dtype=np.float32), terminal=done, truncated=truncated,
            incarnation=self.incarnation, sender=self.incarnation,
        )  # fmt: skip
        self.next_seq += 1
        ep.first_step += steps
        ep.frames = ep.frames[-FRAME_STACK:]  # context of the next chunk
        ep.actions, ep.rewards = [], []
        return chunk


class ChunkSink:
    """A rollout sink: every robot's steps into ``builder``, each complete chunk to ``send``."""

    def __init__(
        self, builder: ChunkBuilder, send: Callable[[Chunk], None], offset: int = 0
    ) -> None:
        self.builder = builder
        self.send = send
        self.offset = offset  # the builder's number of this rollout's robot 0 (actor.envs)

    def begin(self, start: Start) -> None:
        for robot, (top, fpv) in enumerate(start.frames):
            self.builder.begin(self.offset + robot, start.episode, top, fpv)

    def step(self, step: Step) -> None:
        for own in step.robots:
            robot_step = (
                dataclasses.replace(own, robot=self.offset + own.robot) if self.offset else own
            )
            chunk = self.builder.step(robot_step)
            if chunk is not None:
                self.send(chunk)

    def end(self, episode: EpisodeEnd) -> None:
        """Chunks end with their episode's last step: nothing is left to send."""
