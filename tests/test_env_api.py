"""The PettingZoo contract and bad input: clear errors, never a crash inside PyBullet."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from common.config import ConfigError, WorldConfig
from services.actor.env import MultiRobotEnv
from tests.conftest import EnvFactory


@pytest.mark.parametrize("robots", [1, 3])
def test_parallel_api_test_passes_without_warnings(robots: int) -> None:
    env = MultiRobotEnv(num_robots=robots, seed=robots, max_steps=150)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            parallel_api_test(env, num_cycles=200)
    finally:
        env.close()


def test_agents_spaces_and_infos(make_env: EnvFactory) -> None:
    env = make_env(num_robots=3)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"] == env.agents
    assert env.action_space("robot_1").n == 3
    _, rew, term, trunc, info = env.step({a: 1 for a in env.agents})
    keys = {
        "collision",
        "target_distance",
        "nearest_target",
        "at_target",
        "success",
        "r_h",
        "step",
        "collisions",
    }
    for agent in env.possible_agents:
        assert keys <= set(info[agent])
        assert info[agent]["collision"] in ("none", "obstacle", "robot")
        assert isinstance(rew[agent], float) and term[agent] is False and trunc[agent] is False


def test_constructed_from_config_or_keywords() -> None:
    env = MultiRobotEnv(WorldConfig(num_robots=2), num_stains=0, seed=4)
    try:
        assert env.cfg.num_robots == 2 and env.cfg.num_stains == 0 and env.cfg.seed == 4
    finally:
        env.close()


@pytest.mark.parametrize("robots", [0, 9, -1])
def test_num_robots_out_of_range(robots: int) -> None:
    with pytest.raises(ConfigError, match=r"world.num_robots must be between 1 and 8"):
        MultiRobotEnv(num_robots=robots)


def test_unknown_and_badly_typed_fields() -> None:
    with pytest.raises(ConfigError, match="unknown world field.*robots"):
        MultiRobotEnv(robots=2)
    with pytest.raises(ConfigError, match="world.num_robots: expected an integer"):
        MultiRobotEnv(num_robots="2")


def test_crowded_arena_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="too crowded"):
        MultiRobotEnv(arena_side_m=3.0, num_rock_heaps=20)


@pytest.mark.parametrize(
    "actions,message",
    [
        (
            {"robot_0": 3, "robot_1": 0},
            r"action of robot_0 is 3; valid actions: 0 forward, 1 left, 2 right",
        ),
        ({"robot_0": -1, "robot_1": 0}, r"action of robot_0 is -1"),
        ({"robot_0": 1.0, "robot_1": 0}, r"must be an integer"),
        ({"robot_0": True, "robot_1": 0}, r"must be an integer"),
        ({"robot_0": "left", "robot_1": 0}, r"must be an integer"),
        ({"robot_0": 0, "robot_1": 0, "robot_7": 0}, r"unknown agent\(s\) \['robot_7'\]"),
        ({"robot_0": 0}, r"no action for \['robot_1'\]"),
    ],
)
def test_bad_actions(make_env: EnvFactory, actions: dict[str, object], message: str) -> None:
    env = make_env(num_robots=2)
    before = env.robot_poses
    with pytest.raises(ValueError, match=message):
        env.step(actions)  # type: ignore[arg-type]
    assert np.array_equal(env.robot_poses, before)  # nothing moved
    numpy_ints: dict[str, Any] = {"robot_0": np.int64(1), "robot_1": np.int32(2)}
    env.step(numpy_ints)  # still usable; numpy integers are accepted


def test_use_before_reset_and_after_close() -> None:
    env = MultiRobotEnv(num_robots=1)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step({"robot_0": 0})
    env.reset()
    env.close()
    with pytest.raises(RuntimeError, match="after close"):
        env.observe()


def test_placement_errors(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    env.place_robot(0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"would overlap robot\(s\) \[0\]"):
        env.place_robot(1, 0.2, 0.0, 0.0)
    with pytest.raises(ValueError, match="would overlap a wall"):
        env.place_robot(1, 4.9, 0.0, 0.0)
    with pytest.raises(ValueError, match="outside the floor"):
        env.place_robot(1, 7.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="outside the floor"):
        env.place_target(0, math.nan, 0.0)
    with pytest.raises(IndexError, match="robot index 2 out of range"):
        env.place_robot(2, 0.0, 0.0, 0.0)
    with pytest.raises(IndexError, match="moving obstacle index 0 out of range"):
        env.place_moving_obstacle(0, 0.0, 0.0, 0.0)
    assert env.robot_poses[1, 0] != 0.2  # the failed placements changed nothing


def test_render_rgb_array(make_env: EnvFactory) -> None:
    env = MultiRobotEnv(num_robots=1, render_mode="rgb_array")
    try:
        env.reset()
        frame = env.render()
        assert frame is not None and frame.shape == (512, 512, 3) and frame.dtype == np.uint8
    finally:
        env.close()
    with pytest.raises(ValueError, match="render_mode"):
        MultiRobotEnv(render_mode="human")
