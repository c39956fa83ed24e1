"""What an actor steps with, built from the run's config in one place: its simulators (with
overlap, in a process of their own: :class:`~services.actor.simproc.SimProcess`), the policy on
a swapped pair of networks (:func:`~services.actor.policy.assemble_policy`), the rollouts that
step every simulator under that one policy (:class:`~services.actor.vector.Rollouts`), the
chunks they cut, and the run's steps that set epsilon (:class:`~services.actor.run_steps.RunSteps`).

Every simulator starts an episode stream of its own and the policy a random stream of its own
(:mod:`common.seeds`), so no two simulators of a run share a start. The forward is compiled (or
not) for the batch sizes the rollouts will ask for (:func:`~services.actor.vector.forward_batches`)
before they are built. No socket and no thread here: the chunks go to ``enqueue``, the node's.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable

import numpy as np
import torch

from common.codec import Codec
from common.config import Config
from common.model import build_network
from common.precision import torch_device
from common.seeds import policy_seed, simulator_seed
from common.wire import Chunk
from services.actor.chunker import ChunkBuilder, ChunkSink
from services.actor.env import MultiRobotEnv, Simulator
from services.actor.policy import SwappedNetwork, assemble_policy
from services.actor.rollout import Rollout
from services.actor.run_steps import RunSteps
from services.actor.simproc import SimProcess
from services.actor.vector import Rollouts, forward_batches, overlap_on

log = logging.getLogger("tfd.actor")


class Stepping:
    """Actor ``actor_id``'s simulators, policy, rollouts and chunks (the module doc); its
    chunks are named by ``incarnation``. :meth:`step` is one step of every simulator."""

    def __init__(
        self, config: Config, actor_id: int, incarnation: int, enqueue: Callable[[Chunk], None]
    ) -> None:
        ac, robots = config.actor, config.world.num_robots
        self.run_steps = RunSteps(config.exploration, robots, actor_id, ac.actors)
        self.sims = (  # with overlap, the simulators live in a process of their own
            SimProcess(config.world, config.reward, ac.envs, ac.step_nice)
            if overlap_on(ac.overlap, ac.envs) else None
        )  # fmt: skip
        self.envs: list[Simulator] = (
            list(self.sims.envs) if self.sims is not None
            else [MultiRobotEnv(config.world, config.reward) for _ in range(ac.envs)]
        )  # fmt: skip
        for k, env in enumerate(self.envs):  # each simulator its own episode stream
            env.reset(seed=simulator_seed(config.world.seed, actor_id, k))
        torch.set_num_threads(ac.torch_threads)
        device = torch_device(ac.device, "actor.device")
        ready = assemble_policy(
            build_network(config.learner.variant, device).eval(),
            np.random.default_rng(policy_seed(config.world.seed, actor_id)),
            forward_batches(ac.envs, robots, self.sims is not None), ac.precision, ac.compile,
            swapped=True,
        )  # fmt: skip
        assert ready.nets is not None
        self.nets: SwappedNetwork = ready.nets
        self.policy, self.precision, self.compiled = ready.policy, ready.precision, ready.compiled
        log.info("actor %d policy on %s, precision %s", actor_id, device,
                 self.precision.describe())  # fmt: skip
        self.chunks = ChunkBuilder(actor_id, robots * ac.envs, ac.chunk_steps, incarnation)
        self.rollout = self._rollouts(actor_id, robots, config.replay.codec, enqueue)
        log.info("actor %d policy forward %s", actor_id, self.compiled.describe())
        if ac.envs > 1:
            where = f"on (simulators in process {self.sims.pid})" if self.sims else "off"
            log.info("actor %d steps %d simulators (%d robots), overlap %s", actor_id, ac.envs,
                     robots * ac.envs, where)  # fmt: skip

    def _rollouts(
        self, actor_id: int, robots: int, codec: Codec, enqueue: Callable[[Chunk], None]
    ) -> Rollouts:
        """The simulators' rollouts under one policy; simulator ``k``'s robots are the
        actor's ``k * robots`` onwards, its episodes numbered with the others'."""
        numbers = itertools.count()  # one episode numbering across the simulators
        return Rollouts(
            [
                Rollout(
                    env, self.policy, [ChunkSink(self.chunks, enqueue, offset=k * robots)],
                    codec, actor=actor_id, global_step=lambda: self.global_step,
                    numbers=lambda: next(numbers), sim=k,
                )
                for k, env in enumerate(self.envs)
            ],
            self.policy, self.sims,
        )  # fmt: skip

    def give_way_to(self, give_way: Callable[[], None]) -> None:
        """Each simulator in this process calls ``give_way`` before each step and each render
        (with overlap, the simulators hold no GIL here)."""
        for env in self.envs:
            if isinstance(env, MultiRobotEnv):
                env.give_way = give_way

    @property
    def global_step(self) -> int:
        """The run's env steps as this actor sees them (:class:`RunSteps`)."""
        return self.run_steps.global_step(self.rollout.counters.env_steps)

    def step(self) -> None:
        """One step of every simulator, at this actor's epsilon now."""
        self.rollout.step(self.run_steps.epsilon(self.rollout.counters.env_steps))

    def close(self) -> None:
        """Close the rollouts and the simulators."""
        self.rollout.close()
        for env in self.envs:
            env.close()
