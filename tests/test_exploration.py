"""epsilon schedules: the paper's linear decay, the Ape-X ladder, epsilon-greedy."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ExplorationConfig
from common.exploration import apex_epsilon, epsilon, epsilon_greedy, linear_epsilon


def test_linear_schedule_of_the_paper() -> None:
    cfg = ExplorationConfig()
    assert [epsilon(cfg, s) for s in (0, 400_000, 800_000, 2_000_000)] == pytest.approx(
        [1.0, 0.55, 0.1, 0.1]
    )
    assert linear_epsilon(-5, 1.0, 0.1, 10) == 1.0


def test_apex_ladder() -> None:
    got = [apex_epsilon(i, 8) for i in range(8)]
    assert got == pytest.approx([0.4 ** (1 + 7 * i / 7) for i in range(8)])
    assert got[0] == pytest.approx(0.4) and got[-1] == pytest.approx(0.4**8)
    assert apex_epsilon(0, 1) == 0.4
    assert epsilon(ExplorationConfig(schedule="apex"), 10**9, actor=3, actors=8) == pytest.approx(
        got[3]
    )
    assert apex_epsilon(8, 8) == got[0] and apex_epsilon(11, 8) == got[3]  # joined hosts' ids
    with pytest.raises(ValueError, match="out of range"):
        apex_epsilon(-1, 8)


def test_epsilon_greedy_frequencies() -> None:
    rng = np.random.default_rng(0)
    q = np.tile(np.array([[0.0, 5.0, 1.0]], dtype=np.float32), (20_000, 1))
    assert np.all(epsilon_greedy(q, 0.0, rng) == 1)
    uniform = np.bincount(epsilon_greedy(q, 1.0, rng), minlength=3) / len(q)
    assert uniform == pytest.approx([1 / 3] * 3, abs=0.02)
    mixed = np.bincount(epsilon_greedy(q, 0.3, rng), minlength=3) / len(q)
    assert mixed == pytest.approx([0.1, 0.8, 0.1], abs=0.02)
