"""Shared fixtures: worlds built from the real simulator, closed after each test."""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bench.harness import tfd_argv
from common.wire import ActorStatus
from services.actor.env import MultiRobotEnv

EnvFactory = Callable[..., MultiRobotEnv]

# An arena with nothing in it but walls and targets: scenes for the rule tests are placed by hand.
EMPTY = {"num_rock_heaps": 0, "num_plants": 0, "num_moving_obstacles": 0, "num_stains": 0}


def actor_status(
    actor: int, env_steps: int, episodes: int, weights_version: int, steps_per_s: float
) -> ActorStatus:
    """An actor's status with the given figures and quiet defaults for the rest."""
    return ActorStatus(
        actor=actor, env_steps=env_steps, episodes=episodes, weights_version=weights_version,
        steps_per_s=steps_per_s, chunks_sent=6, buffered=1, resends=0, state="ok", waited_s=0.0,
        throttled_s=0.0, outage_s=0.0, dropped=0, duplicates=0, refused=0, stale=0,
        policy_ms_per_step=1.5, env_ms_per_step=4.0, last_delivered_s=0.5, host="h",
        address="10.0.0.2",
    )  # fmt: skip


def tfd(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    """Run the `tfd` command as a user would, in a subprocess."""
    return subprocess.run(
        tfd_argv(*args),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture
def lone() -> Iterator[zenoh.Session]:
    """A real Zenoh session with nobody else (no endpoints, no scouting): a test's queryables
    and asks meet in it, and an ask nobody serves ends unanswered."""
    conf = zenoh.Config()
    for key, value in (("connect/endpoints", "[]"), ("listen/endpoints", "[]"),
                       ("scouting/multicast/enabled", "false")):  # fmt: skip
        conf.insert_json5(key, value)
    with zenoh.open(conf) as s:
        yield s


@pytest.fixture
def make_env() -> Iterator[EnvFactory]:
    """``make_env(**world_fields)`` -> a reset env; ``empty=True`` starts from an empty arena."""
    made: list[MultiRobotEnv] = []

    def factory(empty: bool = False, **fields: Any) -> MultiRobotEnv:
        env = MultiRobotEnv(**({**EMPTY, **fields} if empty else fields))
        made.append(env)
        env.reset(seed=fields.get("seed", 0))
        return env

    yield factory
    for env in made:
        env.close()


def tensorboard_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the event files in ``folder``, read by TensorBoard's own reader: tag ->
    (step, value) in the order written."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    events.Reload()
    return {
        tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]
    }
