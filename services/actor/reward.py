"""The reward and success rules of docs/paper.md §2, as a pure function of one step's outcome.

Per robot, ``r_h`` is, in order of precedence: ``robot_collision`` (-5) if it collided with a robot;
``obstacle_collision`` (-3) if with a wall or obstacle; ``1 - h / (r_p + r_v)`` if it is at a target
(centre distance ``h <= r_p + r_v``); else ``free_step`` (0.03). If every robot's ``r_h`` exceeds
``success_threshold`` (0.7) on distinct targets, each gets ``+ success_bonus`` (120) and the episode
is a success. The learning reward is ``r = p * r_h + (1 - p) * (1 - t / t_max)`` with ``t`` counted
from 1 in each episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from common.config import RewardConfig

NONE, OBSTACLE, ROBOT = 0, 1, 2  # collision kinds of a robot in one step
COLLISION_NAMES = ("none", "obstacle", "robot")


@dataclass(frozen=True)
class StepReward:
    """What the rules make of one step, one entry per robot."""

    r_h: npt.NDArray[np.float64]  # [N] before mixing
    reward: npt.NDArray[np.float64]  # [N] r = p * r_h + (1 - p) * r_t
    at_target: npt.NDArray[np.bool_]  # [N] h <= r_p + r_v
    success: bool


def time_reward(t: int, cfg: RewardConfig) -> float:
    """``r_t = 1 - t / t_max``; negative past ``t_max``."""
    return 1.0 - t / cfg.t_max_steps


def step_reward(
    collision: npt.NDArray[np.int64],
    target_distance: npt.NDArray[np.float64],
    nearest_target: npt.NDArray[np.int64],
    t: int,
    contact_m: float,
    cfg: RewardConfig,
) -> StepReward:
    """Rewards of step ``t`` (1-based) given each robot's collision kind and nearest target."""
    at_target = target_distance <= contact_m
    r_h = np.where(at_target, 1.0 - target_distance / contact_m, cfg.free_step)
    r_h = np.where(collision == OBSTACLE, cfg.obstacle_collision, r_h)
    r_h = np.where(collision == ROBOT, cfg.robot_collision, r_h)
    distinct = len(np.unique(nearest_target)) == len(nearest_target)
    success = bool(np.all(r_h > cfg.success_threshold)) and distinct
    if success:
        r_h = r_h + cfg.success_bonus
    reward = cfg.mix_p * r_h + (1.0 - cfg.mix_p) * time_reward(t, cfg)
    return StepReward(r_h, reward, at_target, success)
