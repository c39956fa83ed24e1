"""The rules of docs/paper.md §2 as a pure function, on hand-made numbers."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import RewardConfig
from services.actor.reward import NONE, OBSTACLE, ROBOT, step_reward

CFG = RewardConfig()
CONTACT = 0.55  # r_p + r_v = 0.3 + 0.25
FAR = 3.0


def run(collision: list[int], dist: list[float], nearest: list[int], t: int = 1):  # type: ignore[no-untyped-def]
    return step_reward(
        np.array(collision, np.int64), np.array(dist), np.array(nearest, np.int64), t, CONTACT, CFG
    )


def mix(r_h: float, t: int) -> float:
    return 0.7 * r_h + 0.3 * (1 - t / 200)


def test_each_case_and_precedence() -> None:
    out = run(
        [NONE, OBSTACLE, ROBOT, NONE, ROBOT], [FAR, FAR, FAR, 0.11, 0.0], [0, 1, 2, 3, 4], t=7
    )
    assert out.r_h.tolist() == pytest.approx([0.03, -3.0, -5.0, 1 - 0.11 / 0.55, -5.0])
    assert out.reward.tolist() == pytest.approx([mix(r, 7) for r in out.r_h])
    assert out.at_target.tolist() == [False, False, False, True, True]
    assert not out.success


def test_on_target_value_at_the_rim_and_centre() -> None:
    out = run([NONE, NONE, NONE], [0.0, 0.55, 0.5501], [0, 1, 2])
    assert out.r_h.tolist() == pytest.approx([1.0, 0.0, 0.03])


def test_success_adds_the_bonus_to_everyone() -> None:
    out = run([NONE, NONE], [0.0, 0.1], [1, 0], t=40)
    assert out.success
    assert out.r_h.tolist() == pytest.approx([121.0, 1 - 0.1 / 0.55 + 120])
    assert out.reward.tolist() == pytest.approx([mix(121.0, 40), mix(1 - 0.1 / 0.55 + 120, 40)])


def test_no_success_unless_every_robot_is_above_threshold() -> None:
    h = 0.55 * 0.3  # r_h exactly 0.7: not above
    assert not run([NONE, NONE], [0.0, h], [0, 1]).success
    assert run([NONE, NONE], [0.0, h - 1e-6], [0, 1]).success
    assert not run([NONE, OBSTACLE], [0.0, 0.0], [0, 1]).success


def test_two_robots_on_one_target_is_no_success() -> None:
    assert not run([NONE, NONE], [0.01, 0.02], [0, 0]).success


def test_time_reward_goes_negative_after_t_max() -> None:
    assert run([NONE], [FAR], [0], t=200).reward[0] == pytest.approx(0.7 * 0.03)
    assert run([NONE], [FAR], [0], t=400).reward[0] == pytest.approx(0.7 * 0.03 - 0.3)
