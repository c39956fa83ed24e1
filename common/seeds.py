"""Every seed of a run, worked out in one place.

A run has one world seed (``world.seed``). From it come:

- :func:`simulator_seed`: the start of one simulator's episode stream. Each simulator of each
  actor gets its own, including the first one of every actor, so no two simulators of a run ever
  replay the same sequence of start poses. A simulator then draws every later episode from that
  stream, never reseeding.
- :func:`policy_seed`: an actor's exploration stream (epsilon-greedy draws).
- :func:`episode_seed`: episode ``k`` of a process that reseeds each episode (``tfd train
  --local`` from the world seed, ``tfd eval`` from its ``--seed``), so two runs with one seed
  face the same start poses.

The first two pack their parts into one integer bit field by bit field, so distinct
``(actor, simulator)`` pairs give distinct integers (the map is injective), and NumPy's
``SeedSequence`` hashes each into an independent stream. The integer stays below 2**63 so that
it crosses msgpack (the simulators' process) unchanged.
"""

from __future__ import annotations

WORLD_BITS = 32  # world.seed: 0 <= seed < 2**32
ACTOR_BITS = 20  # actor ids
SIM_BITS = 8  # simulators per actor (actor.envs is at most 64)
ROLE_SIMULATOR = 0
ROLE_POLICY = 1


def _field(value: int, bits: int, name: str) -> int:
    if not 0 <= value < 1 << bits:
        raise ValueError(f"{name} must be between 0 and {(1 << bits) - 1}, got {value}")
    return value


def _pack(role: int, world_seed: int, actor: int, sim: int) -> int:
    packed = _field(world_seed, WORLD_BITS, "world seed")
    packed = packed << ACTOR_BITS | _field(actor, ACTOR_BITS, "actor id")
    packed = packed << SIM_BITS | _field(sim, SIM_BITS, "simulator index")
    return packed << 1 | role


def simulator_seed(world_seed: int, actor: int, sim: int) -> int:
    """The seed that starts simulator ``sim`` of actor ``actor``: distinct for every pair."""
    return _pack(ROLE_SIMULATOR, world_seed, actor, sim)


def policy_seed(world_seed: int, actor: int) -> int:
    """The seed of actor ``actor``'s exploration; never equal to any simulator's."""
    return _pack(ROLE_POLICY, world_seed, actor, 0)


def episode_seed(base: int, episode: int) -> int:
    """The seed of episode ``episode`` of a process that reseeds every episode."""
    return base + episode
