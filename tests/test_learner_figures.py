"""The update rate of both trainers' ``learner.jsonl`` rows."""

from __future__ import annotations

import pytest

from services.learner.update import WindowRate


def test_each_row_rate_is_over_the_updates_since_the_row_before() -> None:
    rate = WindowRate(at=0.0, updates=100)
    assert rate.read(300, now=10.0) == pytest.approx(20.0)
    # a slow stretch shows as itself, not averaged into the run's mean (12.5 since the start)
    assert rate.read(350, now=20.0) == pytest.approx(5.0)
    assert rate.read(350, now=20.0) == 0.0  # no time, no updates: no division by zero
