"""The telemetry an env's state makes, for the viewer: built in one place for the actor service
and for ``tfd eval --record``.

:class:`TelemetrySink` is a rollout sink (:mod:`services.actor.rollout`) that draws every pose,
frames when ``frames_due`` says so, and each episode's end, through any
:class:`TelemetryReceiver`: the viewer's ``RerunDrawer`` in a recording, Zenoh publishers in the
actor.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from common.wire import EpisodeEnd, Frames, Poses
from services.actor.env import Simulator

if TYPE_CHECKING:
    from services.actor.rollout import Start, Step

Observations = dict[str, dict[str, npt.NDArray[np.uint8]]]


class TelemetryReceiver(Protocol):
    """What telemetry is drawn with (``services.viewer.recorder.RerunDrawer`` is one)."""

    def on_poses(self, msg: Poses) -> None: ...
    def on_frames(self, msg: Frames) -> None: ...
    def on_episode(self, msg: EpisodeEnd) -> None: ...


def poses_of(env: Simulator, actor: int, episode: int, step: int, sim: int = 0) -> Poses:
    """Robots, moving obstacles and targets of ``env`` (the actor's simulator ``sim``) now."""
    f32 = np.float32
    return Poses(
        actor, episode, step, env.robot_poses.astype(f32),
        env.moving_obstacle_poses.astype(f32), env.target_positions.astype(f32), sim,
    )  # fmt: skip


def frames_of(
    obs: Observations, agents: list[str], actor: int, episode: int, step: int, sim: int = 0
) -> Frames:
    """Every robot's single top crop and first-person frame of ``obs``."""
    top = np.stack([obs[a]["top"] for a in agents])  # [N, H, W]
    fpv = np.stack([obs[a]["fpv"] for a in agents])
    return Frames(actor, episode, step, top, fpv, sim)


class TelemetrySink:
    """Poses at every step (and at an episode's start), frames when ``frames_due(env_steps)``,
    and each episode's :class:`~common.wire.EpisodeEnd`, of the actor's simulator ``sim``."""

    def __init__(
        self,
        env: Simulator,
        actor: int,
        recorder: TelemetryReceiver,
        frames_due: Callable[[int], bool],
        sim: int = 0,
    ) -> None:
        self.env = env
        self.actor = actor
        self.sim = sim
        self.recorder = recorder
        self.frames_due = frames_due

    def _draw(self, obs: Observations, episode: int, env_steps: int) -> None:
        self.recorder.on_poses(poses_of(self.env, self.actor, episode, env_steps, self.sim))
        if self.frames_due(env_steps):
            agents = self.env.possible_agents
            frames = frames_of(obs, agents, self.actor, episode, env_steps, self.sim)
            self.recorder.on_frames(frames)

    def begin(self, start: Start) -> None:
        self._draw(start.obs, start.episode, start.env_steps)

    def step(self, step: Step) -> None:
        self._draw(step.obs, step.episode, step.env_steps)

    def end(self, episode: EpisodeEnd) -> None:
        self.recorder.on_episode(episode)
