"""epsilon-greedy exploration (docs/paper.md §5, §7), shared by the actors and the local trainer.

- the paper: epsilon falls linearly from 1.0 to 0.1 over the first 800,000 global environment
  steps (all actors together), then stays at 0.1;
- Ape-X: actor ``i`` of ``N`` keeps ``epsilon_i = 0.4 ** (1 + 7 i / (N - 1))`` (ids from
  ``N`` on, of hosts that joined, take rung ``i mod N``);
- testing: 0.01.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from common.config import ExplorationConfig

APEX_BASE = 0.4
APEX_ALPHA = 7.0


def linear_epsilon(step: int, start: float, end: float, decay_steps: int) -> float:
    """epsilon after ``step`` global environment steps of a linear decay."""
    frac = min(max(step, 0) / decay_steps, 1.0)
    return start + frac * (end - start)


def apex_epsilon(
    actor: int, actors: int, base: float = APEX_BASE, alpha: float = APEX_ALPHA
) -> float:
    """The Ape-X ladder over ``actors`` rungs (``actor.actors``); a single actor gets ``base``.

    The ladder does not follow the live count: an actor's epsilon depends on its id alone, and
    an id beyond the rungs (a host that joined, ``tfd join``) takes rung ``actor % actors``, so
    hosts may come and go without moving anyone else's epsilon."""
    if actor < 0 or actors < 1:
        raise ValueError(f"actor index {actor} out of range for {actors} actors")
    actor %= actors
    if actors == 1:
        return base
    return float(base ** (1 + alpha * actor / (actors - 1)))


def epsilon(cfg: ExplorationConfig, global_step: int, actor: int = 0, actors: int = 1) -> float:
    """The configured schedule's epsilon for ``actor`` at ``global_step``."""
    if cfg.schedule == "apex":
        return apex_epsilon(actor, actors)
    return linear_epsilon(global_step, cfg.epsilon_start, cfg.epsilon_end, cfg.epsilon_decay_steps)


def epsilon_greedy(
    q: npt.NDArray[np.float32], eps: float, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    """Per row of ``q`` ``[R, A]``: a uniform action with probability ``eps``, else argmax."""
    greedy = np.argmax(q, axis=1)
    explore = rng.random(len(q)) < eps
    return np.where(explore, rng.integers(q.shape[1], size=len(q)), greedy).astype(np.int64)
