"""The target ``tfd bench learn`` holds a trained network to (its own run and each ablation arm):
greedy test successes at least :data:`RANDOM_FACTOR` times the uniform-random policy's on the
same start poses, and at least :data:`MIN_RATE` of the test episodes."""

from __future__ import annotations

from dataclasses import dataclass

from common.config import Config
from common.model import QNetwork
from services.evaluate import EvalResult, evaluate

RANDOM_FACTOR = 3.0  # greedy successes >= 3x random's ...
MIN_RATE = 0.2  # ... and >= 20 % of the test episodes


def ratio(a: float, b: float) -> float:
    """``a / b``; infinite when only ``b`` is 0, 0 when both are."""
    return a / b if b else (float("inf") if a else 0.0)


def meets(successes: int, episodes: int, random_successes: int) -> bool:
    """Greedy ``successes`` of ``episodes`` against random's on the same poses."""
    return successes >= RANDOM_FACTOR * random_successes and successes >= MIN_RATE * episodes


@dataclass(frozen=True)
class TestProtocol:
    """The test: ``episodes`` episodes from the fixed start poses at ``epsilon``."""

    episodes: int
    epsilon: float

    def test(self, net: QNetwork | None, config: Config) -> EvalResult:
        """``net=None``: the uniform-random policy (epsilon 1)."""
        eps = self.epsilon if net is not None else 1.0
        return evaluate(net, config.world, config.reward, self.episodes, eps)
