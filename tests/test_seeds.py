"""Seeds: every simulator of every actor starts a stream of its own (common.seeds), checked by
value and through real actors' simulators."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from common import config as cfgmod
from common.seeds import episode_seed, policy_seed, simulator_seed
from services.actor.node import ActorNode


def test_every_simulator_and_policy_seed_of_a_run_is_distinct() -> None:
    sims = [simulator_seed(5, a, k) for a, k in itertools.product(range(64), range(64))]
    policies = [policy_seed(5, a) for a in range(64)]
    assert len(set(sims + policies)) == len(sims) + len(policies)
    assert simulator_seed(5, 1, 0) != simulator_seed(6, 1, 0)
    assert max(sims + policies) < 2**63  # crosses msgpack to the simulators' process


@pytest.mark.parametrize(("world", "actor", "sim"), [(-1, 0, 0), (0, -1, 0), (0, 0, 256)])
def test_a_seed_part_out_of_range_is_refused(world: int, actor: int, sim: int) -> None:
    with pytest.raises(ValueError, match="must be between 0 and"):
        simulator_seed(world, actor, sim)


def test_an_episode_seed_counts_from_its_base() -> None:
    assert [episode_seed(100, k) for k in range(3)] == [100, 101, 102]


def first_starts(actor: int, envs: int) -> list[bytes]:
    """The frames of the first episode of each simulator of a real actor, as it builds them."""
    overrides = [f"actor.envs={envs}", "actor.overlap=off", "actor.compile=off"]
    node = ActorNode(cfgmod.load(preset="smoke", overrides=overrides), actor)
    try:
        starts = []
        for env in node.envs:
            obs, _ = env.reset()  # the next episode of the simulator's own stream
            starts.append(
                b"".join(np.ascontiguousarray(o).tobytes() for o in obs["robot_0"].values())
            )
        return starts
    finally:
        node.close()


def test_two_actors_of_one_run_never_share_a_start() -> None:
    """With one simulator each (the smoke preset), and with two each, no two simulators of two
    actors start from the same pose."""
    single = first_starts(0, 1) + first_starts(1, 1)
    assert single[0] != single[1]
    double = first_starts(0, 2) + first_starts(1, 2)
    assert len(set(double)) == 4
