"""The learner's policy-lag figures, by hand."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.policy_lag import LagFigures, PolicyLag, summary


def test_summary_is_mean_median_and_95th_percentile() -> None:
    assert summary(np.arange(21, dtype=np.float64)) == (10.0, 10.0, 19.0)
    assert summary(np.array([4.0])) == (4.0, 4.0, 4.0)
    assert all(math.isnan(x) for x in summary(np.zeros(0)))


def test_lag_in_versions_and_seconds_over_one_window() -> None:
    lag = PolicyLag()
    for version, at in ((0, 100.0), (1, 110.0), (2, 125.0)):
        lag.published(version, at)
    lag.observe(np.array([0, 1, -1], np.int32), current=2, now_s=130.0)  # -1: not counted
    lag.observe(np.array([1, -1], np.int32), current=2, now_s=140.0)
    figures = lag.window()
    # versions behind: 2, 1, 1; seconds since publication: 30, 20, 30
    assert (figures.rows, figures.timed) == (3, 3)
    assert figures.lag_versions_mean == pytest.approx(4 / 3)
    assert figures.lag_versions_p50 == 1.0 and figures.lag_versions_p95 == pytest.approx(1.9)
    assert figures.lag_s_mean == pytest.approx(80 / 3)
    assert (figures.lag_s_p50, figures.lag_s_p95) == (30.0, 30.0)
    assert figures.known() == {
        "lag_versions_mean": 1.333, "lag_versions_p50": 1.0, "lag_versions_p95": 1.9,
        "lag_s_mean": 26.667, "lag_s_p50": 30.0, "lag_s_p95": 30.0,
    }  # fmt: skip
    empty = lag.window()  # a new window: nothing observed since
    assert (empty.rows, empty.timed) == (0, 0) and math.isnan(empty.lag_versions_mean)
    assert empty.known() == {}


def test_versions_never_published_here_count_in_versions_only() -> None:
    lag = PolicyLag()
    lag.published(5, 50.0)  # a restarted learner: versions 3 and 4 came from its predecessor
    lag.observe(np.array([3, 5, 4, 7], np.int32), current=5, now_s=54.0)
    figures = lag.window()
    assert (figures.rows, figures.timed) == (4, 1)
    assert figures.lag_versions_mean == pytest.approx((2 + 0 + 1 - 2) / 4)  # 7: ahead of it
    assert (figures.lag_s_mean, figures.lag_s_p95) == (4.0, 4.0)
    only_versions = LagFigures(rows=1, timed=0, lag_versions_mean=2.0)
    assert only_versions.known() == {"lag_versions_mean": 2.0}


def test_only_the_newest_publication_times_are_kept() -> None:
    lag = PolicyLag(keep=2)
    for version in range(3):
        lag.published(version, 10.0 * version)
    lag.published(1, 25.0)  # published again: the newer time counts
    lag.observe(np.array([0, 1, 2], np.int32), current=2, now_s=30.0)
    figures = lag.window()
    assert (figures.rows, figures.timed) == (3, 2)  # version 0 was forgotten
    assert figures.lag_s_mean == pytest.approx((5.0 + 10.0) / 2)
    with pytest.raises(ValueError, match="keep"):
        PolicyLag(keep=0)


def test_the_replay_measures_the_freshness_of_arriving_chunks() -> None:
    from services.replay.flow import Freshness
    from tests.test_outbox import chunk

    fresh = Freshness()
    fresh.arrived(replace(chunk(0), weights_version=3), 0.0)  # no learner version yet: unknown
    assert fresh.window().rows == 0 and math.isnan(fresh.figures.lag_s_p95)
    fresh.learner_at(4, 10.0)
    fresh.learner_at(5, 12.0)
    fresh.learner_at(4, 13.0)  # an older request arriving late changes nothing
    fresh.arrived(replace(chunk(1), weights_version=5), 13.0)
    fresh.arrived(replace(chunk(2), weights_version=4), 14.0)
    figures = fresh.window()
    assert figures.rows == 2 and figures.lag_versions_mean == 0.5 and figures.lag_s_p95 > 3.0
    assert fresh.window() is figures, "a window without inserts keeps the last figures"
