"""Frames as the network sees them: crops, grey fill, first-person view, stacks, determinism."""

from __future__ import annotations

import math

import numpy as np

from common.framestack import FrameStack
from services.actor.camera import GREY_FILL
from tests.conftest import EnvFactory

HALF = 5.0
FLOOR_MIN, ROBOT_MAX = 150, 60  # floor is light sand, robots black


def test_frames_are_single_grayscale_64(make_env: EnvFactory) -> None:
    env = make_env(num_robots=3)
    obs = env.observe()
    assert sorted(obs) == ["robot_0", "robot_1", "robot_2"]
    for o in obs.values():
        assert set(o) == {"top", "fpv"}
        for frame in o.values():
            assert frame.shape == (64, 64) and frame.dtype == np.uint8
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())


def test_crop_is_centred_on_its_robot(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1)
    env.place_target(0, -4.0, -4.0)
    env.place_robot(0, 1.0, 2.0, 0.0)
    top = env.observe()["robot_0"]["top"].astype(int)
    assert top[30:34, 30:34].min() < ROBOT_MAX  # the black robot (3 x 2 px) at the centre
    assert top[40, 20] > FLOOR_MIN  # open floor at world (-1.0, 0.5)
    env.place_robot(0, -1.0, -2.0, 0.0)
    top2 = env.observe()["robot_0"]["top"].astype(int)
    assert top2[30:34, 30:34].min() < ROBOT_MAX


def test_crop_shows_heading_by_the_white_front(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1, top_render_px=512)  # fine render: the stripe shows
    env.place_target(0, -4.0, -4.0)
    env.place_robot(0, 0.0, 0.0, 0.0)
    east = env.observe()["robot_0"]["top"].astype(int)
    env.place_robot(0, 0.0, 0.0, math.pi)
    west = env.observe()["robot_0"]["top"].astype(int)
    # facing +x the front (right of centre) is brighter than the back; facing -x the reverse
    assert east[31:33, 33].mean() > east[31:33, 30].mean()
    assert west[31:33, 30].mean() > west[31:33, 33].mean()


def test_grey_fill_at_a_corner(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1)
    env.place_target(0, 3.0, -3.0)
    env.place_robot(0, -HALF + 0.3, HALF - 0.3, 0.0)  # top-left corner
    top = env.observe()["robot_0"]["top"]
    # T ends 0.25 m of wall + 0.3 m beyond the robot: ~3 px of the 32 px half-crop
    assert np.all(top[:26, :] == GREY_FILL)
    assert np.all(top[:, :26] == GREY_FILL)
    assert np.count_nonzero(top[40:, 40:] == GREY_FILL) == 0
    assert top[50, 50] > FLOOR_MIN


def test_grey_fill_at_an_edge(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1)
    env.place_target(0, -3.0, -3.0)
    env.place_robot(0, HALF - 0.3, 0.0, math.pi)  # right edge
    top = env.observe()["robot_0"]["top"]
    assert np.all(top[:, 38:] == GREY_FILL)
    # T spans 10.5 m of the crop's 11 m vertically: one grey row at the top and at the bottom
    assert np.count_nonzero(top[2:-2, :26] == GREY_FILL) == 0


def test_no_grey_in_the_middle_of_the_arena(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=1, top_crop_scale=1.0)
    env.place_target(0, -3.0, -3.0)
    env.place_robot(0, 0.0, 0.0, 0.0)
    top = env.observe()["robot_0"]["top"]
    # with w = arena side the crop of a centred robot stays inside T (walls at the border)
    assert np.count_nonzero(top[2:-2, 2:-2] == GREY_FILL) == 0


def test_first_person_sees_what_is_ahead(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2)
    env.place_target(0, -4.0, -4.0)
    env.place_target(1, -3.0, -4.0)
    env.place_robot(1, 1.0, 0.0, 0.0)
    env.place_robot(0, 0.0, 0.0, 0.0)  # looking straight at robot 1's back
    seeing = env.observe()["robot_0"]["fpv"].astype(int)
    env.place_robot(0, 0.0, 0.0, math.pi)  # looking away
    away = env.observe()["robot_0"]["fpv"].astype(int)
    centre = (
        slice(45, 60),
        slice(24, 40),
    )  # the camera is above the robot: it fills the lower half
    assert seeing[centre].mean() < ROBOT_MAX < away[centre].mean()


def test_stack_at_reset_repeats_the_first_frames(make_env: EnvFactory) -> None:
    env = make_env(num_robots=2)
    obs, _ = env.reset(seed=3)
    stacks = {a: (FrameStack(4), FrameStack(4)) for a in env.agents}
    states = {a: (t.reset(obs[a]["top"]), f.reset(obs[a]["fpv"])) for a, (t, f) in stacks.items()}
    for agent, (top, fpv) in states.items():
        assert top.shape == fpv.shape == (4, 64, 64)
        assert all(np.array_equal(top[k], obs[agent]["top"]) for k in range(4))
        assert all(np.array_equal(fpv[k], obs[agent]["fpv"]) for k in range(4))
    obs2 = env.step(dict.fromkeys(env.agents, 0))[0]
    top_stack, _ = stacks["robot_0"]
    nxt = top_stack.push(obs2["robot_0"]["top"])
    assert np.array_equal(nxt[3], obs2["robot_0"]["top"]) and np.array_equal(
        nxt[0], obs["robot_0"]["top"]
    )


def _rollout(env, steps: int) -> tuple[list[np.ndarray], list[float]]:  # type: ignore[no-untyped-def]
    obs, _ = env.reset(seed=11)
    rng = np.random.default_rng(5)
    frames = [obs[a][k] for a in env.possible_agents for k in ("top", "fpv")]
    rewards: list[float] = []
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
        obs, rew, *_ = env.step({a: int(rng.integers(3)) for a in env.agents})
        frames += [obs[a][k] for a in env.possible_agents for k in ("top", "fpv")]
        rewards += list(rew.values())
    return frames, rewards


def test_same_seed_same_observations_and_rewards(make_env: EnvFactory) -> None:
    a = make_env(num_robots=3, seed=11)
    b = make_env(num_robots=3, seed=11)
    frames_a, rewards_a = _rollout(a, 60)
    frames_b, rewards_b = _rollout(b, 60)
    assert rewards_a == rewards_b
    assert all(np.array_equal(x, y) for x, y in zip(frames_a, frames_b, strict=True))
    c = make_env(num_robots=3, scene_seed=12)
    frames_c, _ = _rollout(c, 5)
    assert not all(np.array_equal(x, y) for x, y in zip(frames_a[:12], frames_c[:12], strict=True))


def test_scene_is_fixed_per_scene_seed_and_targets_can_be_redrawn(make_env: EnvFactory) -> None:
    env = make_env(num_robots=3)
    targets = env.target_positions
    env.reset(seed=4)
    assert np.array_equal(env.target_positions, targets)
    redraw = make_env(num_robots=3, redraw_targets_each_episode=True)
    first = redraw.target_positions
    redraw.reset(seed=9)
    assert not np.array_equal(redraw.target_positions, first)
