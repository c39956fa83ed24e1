"""The telemetry messages an env's state makes, for the viewer: built in one place for the actor
service and for ``tfd eval --record``."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from common.wire import Frames, Poses
from services.actor.env import MultiRobotEnv

Observations = dict[str, dict[str, npt.NDArray[np.uint8]]]


def poses_of(env: MultiRobotEnv, actor: int, episode: int, step: int) -> Poses:
    """Robots, moving obstacles and targets of ``env`` now."""
    f32 = np.float32
    return Poses(
        actor, episode, step, env.robot_poses.astype(f32),
        env.moving_obstacle_poses.astype(f32), env.target_positions.astype(f32),
    )  # fmt: skip


def frames_of(obs: Observations, agents: list[str], actor: int, episode: int, step: int) -> Frames:
    """Every robot's single top crop and first-person frame of ``obs``."""
    top = np.stack([obs[a]["top"] for a in agents])  # [N, H, W]
    fpv = np.stack([obs[a]["fpv"] for a in agents])
    return Frames(actor, episode, step, top, fpv)
