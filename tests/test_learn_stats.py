"""The ablation's statistics (bench/learn_stats.py) on hand-made values and curves, and the
state-based floor's inputs and n-step transitions on the real simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import learn_stats as st
from bench.learn_curves import TrainingCurve
from bench.learn_state import NStepReplay, robot_state
from common.transition import RobotStep
from services.actor.rollout import Start, Step
from tests.conftest import EnvFactory


def test_iqm_cuts_a_quarter_at_each_end() -> None:
    assert st.iqm([1, 2, 3]) == 2.0  # 3 values: nothing cut, the mean
    assert st.iqm([100, 2, 3, 4, -50]) == 3.0  # 5 values: one cut at each end
    assert st.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # 8 values: two cut at each end
    assert st.iqm([1, math.inf, 3, 2, 0]) == 2.0  # one run that never reached it is cut
    assert st.iqm([1, math.inf, math.inf]) == math.inf and math.isnan(st.iqm([]))


def test_bootstrap_interval_holds_the_iqm_and_is_reproducible() -> None:
    values = [10, 12, 30, 11, 13]
    low, high = st.bootstrap_ci(values)
    assert low <= st.iqm(values) <= high and low >= 10 and high <= 30
    assert st.bootstrap_ci(values) == (low, high)  # seeded
    assert st.bootstrap_ci([7, 7, 7]) == (7.0, 7.0)
    assert st.bootstrap_ci([1, math.inf, math.inf])[1] == math.inf  # never: stays an end


def curve(counts: list[int], every: int = 100) -> TrainingCurve:
    return TrainingCurve([0.0] * len(counts), [every * (k + 1) for k in range(len(counts))], counts)


def test_steps_to_a_level_and_curves_on_a_grid() -> None:
    c = curve([0, 5, 19, 20, 25, 80])
    assert st.steps_to(c, 20) == 400 and st.steps_to(c, 80) == 600
    assert st.steps_to(c, 81) == math.inf
    grid = np.array([0.0, 99, 100, 250, 600, 1000])
    assert st.on_grid(c, grid).tolist() == [0, 0, 0, 5, 80, 80]
    mid, low, high = st.band([c, curve([0, 10, 20, 30, 40, 50]), c], grid)
    assert mid.tolist() == pytest.approx([0, 0, 0, 20 / 3, 70, 70])  # 3 seeds: the mean
    assert (low <= mid).all() and (mid <= high).all()
    summary = st.summary([4, 30, 25], [c, curve([0, 0, 0]), c])
    assert summary["steps_to_20"] == [400, None, 400] and summary["steps_to_20_iqm"] is None
    assert summary["greedy_iqm"] == pytest.approx(59 / 3)


def test_state_floor_sees_the_true_state_in_the_robots_frame(make_env: EnvFactory) -> None:
    env = make_env(empty=True, num_robots=2, num_moving_obstacles=1)
    env.place_moving_obstacle(0, 0.0, 3.0, 0.0)
    env.place_robot(0, 1.0, 0.0, 0.0)
    env.place_robot(1, -1.0, 0.0, math.pi / 2)
    x = robot_state(env)
    assert x.shape == (2, 4 + 2 * (2 + 1 + 1)) and x.dtype == np.float32
    side = env.cfg.arena_side_m
    assert x[0, :4].tolist() == pytest.approx([2 / side, 0, 1, 0])
    # robot 1 is last of the points seen by robot 0: 2 m behind it; robot 0 seen from robot 1
    # (facing +y) is 2 m to its right
    assert x[0, -2:].tolist() == pytest.approx([-2 / side, 0], abs=1e-6)
    assert x[1, -2:].tolist() == pytest.approx([0, -2 / side], abs=1e-6)
    # the moving obstacle, after the two targets: 3 m ahead-left of robot 0 (facing +x)
    assert x[0, 8:10].tolist() == pytest.approx([-1 / side, 3 / side], abs=1e-6)


def test_n_step_returns_and_bootstraps_of_the_floor(make_env: EnvFactory) -> None:
    env = make_env(num_robots=1)
    replay = NStepReplay(env, capacity=10, n=3, gamma=0.5)
    replay.begin(Start(0, 0, {}, []))

    def step(reward: float, terminal: bool = False) -> None:
        rs = RobotStep(0, b"", b"", 1, reward, terminal=terminal)
        replay.step(Step(0, 0, {}, [rs], {}))

    step(1.0)
    step(2.0)
    assert replay.size == 0  # no window of 3 yet
    step(4.0)
    assert replay.size == 1 and replay.r[0] == 1 + 0.5 * 2 + 0.25 * 4
    assert replay.discount[0] == 0.125  # bootstraps from the state 3 steps on
    step(8.0, terminal=True)  # the end flushes the three left, no bootstrap
    assert replay.size == 4
    assert replay.r[1:4].tolist() == [2 + 0.5 * 4 + 0.25 * 8, 4 + 0.5 * 8, 8]
    assert replay.discount[1:4].tolist() == [0, 0, 0]
