"""Every case of docs/paper.md §2 on a scene placed by hand in the real simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.conftest import EnvFactory

FWD, LEFT, RIGHT = 0, 1, 2
HALF = 5.0  # inner face of the walls in the default 10 m arena


def mix(r_h: float, t: int) -> float:
    return 0.7 * r_h + 0.3 * (1 - t / 200)


def far_targets(env, n: int) -> None:  # type: ignore[no-untyped-def]
    """Targets parked in a corner row, away from the action."""
    for k in range(n):
        env.place_target(k, -4.0 + 0.9 * k, -4.0)


def test_free_step_and_forward_along_heading(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1)
    far_targets(env, 1)
    env.place_robot(0, 0.0, 0.0, math.pi / 2)
    _, rew, term, trunc, info = env.step({"robot_0": FWD})
    assert env.robot_poses[0].tolist() == pytest.approx([0.0, 0.15, math.pi / 2])
    assert info["robot_0"]["collision"] == "none" and info["robot_0"]["r_h"] == pytest.approx(0.03)
    assert rew["robot_0"] == pytest.approx(mix(0.03, 1))
    assert not term["robot_0"] and not trunc["robot_0"]
    env.step({"robot_0": LEFT})
    assert env.robot_poses[0, 2] == pytest.approx(math.pi / 2 + math.radians(15))
    env.step({"robot_0": RIGHT})
    env.step({"robot_0": RIGHT})
    assert env.robot_poses[0, 2] == pytest.approx(math.pi / 2 - math.radians(15))


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, math.pi, -math.pi / 2])
def test_wall_collision_blocks_the_move(make_env: EnvFactory, heading: float) -> None:
    env = make_env(empty=True, num_robots=1)
    env.place_target(0, 0.0, 0.0)
    ux, uy = round(math.cos(heading)), round(math.sin(heading))
    gap = HALF - 0.25 - 0.05  # 5 cm from the wall ahead, facing it
    env.place_robot(0, ux * gap, uy * gap, heading)
    _, rew, _, _, info = env.step({"robot_0": FWD})
    assert info["robot_0"]["collision"] == "obstacle"
    assert rew["robot_0"] == pytest.approx(mix(-3.0, 1))
    assert env.robot_poses[0, :2] == pytest.approx([ux * gap, uy * gap])  # stayed
    gap = HALF - 0.25 - 0.2  # 20 cm: a 15 cm step fits
    env.place_robot(0, ux * gap, uy * gap, heading)
    assert env.step({"robot_0": FWD})[4]["robot_0"]["collision"] == "none"


@pytest.mark.parametrize("kind", ["rock", "plant"])
def test_static_obstacle_collision(make_env: EnvFactory, kind: str) -> None:
    env = make_env(
        empty=True,
        num_robots=1,
        num_rock_heaps=int(kind == "rock"),
        num_plants=int(kind == "plant"),
    )
    far_targets(env, 1)
    env.place_static_obstacle(0, 2.0, 0.0)
    radius = env.world.layout.obstacles[0].radius
    start = 2.0 - radius - 0.25 - 0.5
    env.place_robot(0, start, 0.0, 0.0)
    kinds: list[str] = []
    while "obstacle" not in kinds and len(kinds) < 12:
        kinds.append(env.step({"robot_0": FWD})[4]["robot_0"]["collision"])
    assert kinds[-1] == "obstacle" and set(kinds[:-1]) <= {"none"}
    x_stop = env.robot_poses[0, 0]
    assert x_stop < 2.0 and x_stop == pytest.approx(start + 0.15 * (len(kinds) - 1))
    t = len(kinds) + 1
    assert env.step({"robot_0": FWD})[1]["robot_0"] == pytest.approx(mix(-3.0, t))


def test_moving_obstacle_hits_a_robot_and_bounces(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1, num_moving_obstacles=1)
    far_targets(env, 1)
    env.place_robot(0, 0.0, 0.0, math.pi)
    env.place_moving_obstacle(0, 1.2, 0.0, math.pi)  # coming at the robot along -x
    kinds = []
    for step in range(40):
        info = env.step({"robot_0": LEFT if step % 2 == 0 else RIGHT})[4]
        kinds.append(info["robot_0"]["collision"])
        if kinds[-1] != "none":
            break
    assert kinds[-1] == "obstacle" and 10 <= len(kinds) <= 25
    assert math.cos(env.moving_obstacle_poses[0, 2]) > 0.99  # it bounced back along +x
    x_before = env.moving_obstacle_poses[0, 0]
    env.step({"robot_0": LEFT})
    assert env.moving_obstacle_poses[0, 0] == pytest.approx(x_before + 0.05)


def test_robot_drives_into_moving_obstacle(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1, num_moving_obstacles=1, moving_obstacle_step_m=0.0)
    far_targets(env, 1)
    env.place_moving_obstacle(0, 1.0, 0.0, 0.0)
    env.place_robot(0, 1.0 - 0.2 - 0.25 - 0.1, 0.0, 0.0)
    assert env.step({"robot_0": FWD})[4]["robot_0"]["collision"] == "obstacle"


def test_moving_obstacle_bounces_off_a_wall(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1, num_moving_obstacles=1)
    far_targets(env, 1)
    env.place_robot(0, -3.0, 3.0, 0.0)
    env.place_moving_obstacle(0, HALF - 0.5, 0.0, math.radians(30))
    for _ in range(20):
        env.step({"robot_0": LEFT})
    direction = env.moving_obstacle_poses[0, 2]
    assert math.cos(direction) < 0 and math.sin(direction) > 0  # x mirrored, y kept
    assert math.degrees(direction) == pytest.approx(150, abs=1)


def test_robot_robot_collision_both_get_minus_five(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    far_targets(env, 2)
    env.place_robot(0, 0.0, 0.0, 0.0)
    env.place_robot(1, 0.5, 0.0, math.pi / 2)  # across robot 0's path, 7.5 cm ahead
    _, rew, _, _, info = env.step({"robot_0": FWD, "robot_1": FWD})
    assert info["robot_0"]["collision"] == "robot" and info["robot_1"]["collision"] == "robot"
    assert rew["robot_0"] == pytest.approx(mix(-5.0, 1))
    assert env.robot_poses[0, 0] == pytest.approx(0.0)
    assert env.robot_poses[1, 1] == pytest.approx(
        0.15
    )  # robot 1 was hit, but its own move was free
    assert info["robot_0"]["collisions"] == 2


def test_robot_collision_wins_over_obstacle(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    far_targets(env, 2)
    # robot 0 turning left swings its front-left corner into robot 1, its front-right into the wall
    env.place_robot(0, HALF - 0.28, 0.0, 0.0)
    env.place_robot(1, HALF - 0.3, 0.39, 0.0)
    hit_wall, _ = env.world.robot_blockers(0, HALF - 0.28, 0.0)
    assert not hit_wall
    _, rew, _, _, info = env.step({"robot_0": LEFT, "robot_1": RIGHT})
    assert info["robot_0"]["collision"] == "robot"
    assert rew["robot_0"] == pytest.approx(mix(-5.0, 1))
    # the same turn without robot 1 hits only the wall
    env2 = make_env(empty=True, num_robots=1)
    far_targets(env2, 1)
    env2.place_robot(0, HALF - 0.28, 0.0, 0.0)
    assert env2.step({"robot_0": LEFT})[4]["robot_0"]["collision"] == "obstacle"


def test_on_target_value(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    far_targets(env, 2)
    env.place_target(0, 1.0, 1.0)
    env.place_robot(0, 1.1, 1.0, 0.0)  # h = 0.1
    env.place_robot(1, -2.0, 2.0, 0.0)
    _, rew, term, _, info = env.step({"robot_0": LEFT, "robot_1": LEFT})
    r_h = 1 - 0.1 / 0.55
    assert info["robot_0"]["at_target"] and info["robot_0"]["r_h"] == pytest.approx(r_h)
    assert info["robot_0"]["target_distance"] == pytest.approx(0.1)
    assert rew["robot_0"] == pytest.approx(mix(r_h, 1))
    assert not info["robot_1"]["at_target"] and not term["robot_0"]


def test_all_at_target_is_success_and_ends(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    env.place_target(0, -2.0, 0.0)
    env.place_target(1, 2.0, 0.0)
    env.place_robot(0, 2.0, 0.05, 0.0)  # robots need not take "their own" target
    env.place_robot(1, -2.0, 0.0, 1.0)
    _, rew, term, trunc, info = env.step({"robot_0": LEFT, "robot_1": RIGHT})
    assert all(term.values()) and not any(trunc.values())
    assert info["robot_0"]["success"] and info["robot_1"]["success"]
    assert info["robot_1"]["r_h"] == pytest.approx(121.0)
    assert rew["robot_0"] == pytest.approx(mix(1 - 0.05 / 0.55 + 120, 1))
    assert env.agents == []
    with pytest.raises(RuntimeError, match="episode ended"):
        env.step({"robot_0": LEFT, "robot_1": LEFT})


def test_two_robots_on_one_target_is_no_success(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    env.place_target(0, -2.0, 0.0)
    env.place_target(1, 2.0, 0.0)
    env.place_robot(0, -2.0, 0.18, 0.0)  # side by side on target 0, 1 cm apart
    env.place_robot(1, -2.0, -0.18, 0.0)
    _, _, term, _, info = env.step({"robot_0": LEFT, "robot_1": RIGHT})
    assert info["robot_0"]["at_target"] and info["robot_1"]["at_target"]
    assert not info["robot_0"]["success"] and not any(term.values())


def test_fifth_collision_ends_the_episode(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1)
    far_targets(env, 1)
    env.place_robot(0, HALF - 0.3, 0.0, 0.0)
    for k in range(1, 6):
        _, _, term, trunc, info = env.step({"robot_0": FWD})
        assert info["robot_0"]["collisions"] == k
        assert term["robot_0"] == (k == 5) and not trunc["robot_0"]
        assert not info["robot_0"]["success"]
    assert env.agents == []


def test_step_limit_truncates(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1, max_steps=4)
    far_targets(env, 1)
    env.place_robot(0, 0.0, 0.0, 0.0)
    flags = [env.step({"robot_0": LEFT})[2:4] for _ in range(4)]
    assert [(t["robot_0"], u["robot_0"]) for t, u in flags] == [(False, False)] * 3 + [
        (False, True)
    ]


def test_episode_score_is_the_sum_of_mixed_rewards(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1)
    far_targets(env, 1)
    env.place_robot(0, 0.0, 0.0, 0.0)
    total, expected = 0.0, 0.0
    for t in range(1, 31):
        _, rew, _, _, info = env.step({"robot_0": LEFT})
        total += rew["robot_0"]
        expected += mix(info["robot_0"]["r_h"], t)
        assert info["robot_0"]["step"] == t
    assert total == pytest.approx(expected)


def test_reset_starts_free_and_off_target(make_env: EnvFactory) -> None:
    env = make_env(num_robots=4)
    for seed in range(5):
        env.reset(seed=seed)
        _, _, _, _, info = env.step(dict.fromkeys(env.agents, LEFT))
        poses = env.robot_poses
        assert np.all(np.abs(poses[:, :2]) < HALF)
        # headings are spread, not all equal
        assert len({round(float(h), 3) for h in poses[:, 2]}) == 4
        assert all(i["collision"] in ("none", "obstacle", "robot") for i in info.values())
