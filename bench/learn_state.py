"""The state-based floor of ``tfd bench learn --state``: the same task, the same rewards, episodes
and test protocol, but the agent sees the true state instead of images, through a small MLP.

What a pixel agent has to learn on top of the task is seeing: where it is, where the targets
are. An agent handed that state needs no seeing, so the env steps it takes to reach a success
level are the best a pixel agent of the same algorithm can hope for, the anchor the pixel
agent is measured against. The wire, the replay service and the learner service know nothing of
it: it is a bench variant of the local trainer.

Each robot's input (:func:`robot_state`), shared parameters across robots as in the pixel agent:
its position in the arena (x, y over half the side) and heading (cos, sin); then, in its own
frame (x forward, y left, over the arena's side), every target, every other robot and every
moving obstacle. Static obstacles are fixed by ``world.scene_seed``, so the network learns where
they are from positions alone.

The learning is the pixel agent's: epsilon-greedy on ``exploration``, experience replay of
``replay.capacity_transitions`` from ``replay.min_size_transitions`` on, n-step returns
(``learner.n_step``), double DQN with ``learner.loss``, Adam at ``learner.learning_rate``,
``learner.updates_per_env_step`` of batch ``learner.batch_size``, the target copied every
``learner.target_sync_updates`` (or Polyak with ``learner.target_tau``), ``learner.max_grad_norm``.
Episodes go to the run record (``episodes.jsonl`` and TensorBoard), as the local trainer's do.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from common.config import Config, LearnerConfig
from common.exploration import epsilon
from common.framestack import RobotStacks
from common.model import NUM_ACTIONS
from common.run_record import EpisodeRow, RunRecord, new_incarnation
from common.transition import RobotStep
from common.wire import EpisodeEnd
from services.actor.env import MultiRobotEnv
from services.actor.policy import Policy
from services.actor.rollout import Rollout, Start, Step
from services.learner.losses import double_dqn_target, q_taken, td_loss
from services.learner.update import soft_update, sync_target

HIDDEN = 256
F32 = npt.NDArray[np.float32]


def robot_state(env: MultiRobotEnv) -> F32:
    """``[robots, features]``: each robot's pose, then targets, other robots and moving obstacles
    in its own frame (see the module's docstring)."""
    cfg = env.cfg
    poses = env.robot_poses
    others = [env.target_positions[:, :2], env.moving_obstacle_poses[:, :2]]
    rows = []
    for i, (x, y, h) in enumerate(poses):
        c, s = math.cos(h), math.sin(h)
        points = np.concatenate([*others, np.delete(poses[:, :2], i, axis=0)])
        rel = points - (x, y)
        local = np.stack([rel[:, 0] * c + rel[:, 1] * s, rel[:, 1] * c - rel[:, 0] * s], axis=1)
        own = [2 * x / cfg.arena_side_m, 2 * y / cfg.arena_side_m, c, s]
        rows.append(np.concatenate([own, (local / cfg.arena_side_m).ravel()]))
    return np.asarray(rows, dtype=np.float32)


def mlp(features: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(features, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
        nn.Linear(HIDDEN, NUM_ACTIONS),
    )  # fmt: skip


class StatePolicy(Policy):
    """Epsilon-greedy on the MLP's Q values of each robot's true state (the frames the rollout
    stacks are not looked at)."""

    def __init__(self, env: MultiRobotEnv, net: nn.Module, rng: np.random.Generator) -> None:
        super().__init__(None, rng)
        self.env, self.mlp = env, net

    def act(self, stacks: RobotStacks, eps: float) -> npt.NDArray[np.int64]:
        robots = self.env.cfg.num_robots
        if eps >= 1.0:
            return self.rng.integers(NUM_ACTIONS, size=robots).astype(np.int64)
        with torch.no_grad():
            q = self.mlp(torch.from_numpy(robot_state(self.env))).numpy()
        explore = self.rng.random(robots) < eps
        random = self.rng.integers(NUM_ACTIONS, size=robots)
        return np.where(explore, random, q.argmax(axis=1)).astype(np.int64)


class NStepReplay:
    """A rollout sink: each robot's n-step transitions (state, action, discounted return, state
    n steps on, its bootstrap factor) into ring buffers of ``capacity``."""

    def __init__(self, env: MultiRobotEnv, capacity: int, n: int, gamma: float) -> None:
        self.env, self.n, self.gamma, self.capacity = env, n, gamma, capacity
        width = robot_state(env).shape[1]
        self.s = np.zeros((capacity, width), np.float32)
        self.s_next = np.zeros((capacity, width), np.float32)
        self.a = np.zeros(capacity, np.int64)
        self.r = np.zeros(capacity, np.float32)
        self.discount = np.zeros(capacity, np.float32)
        self.size = self.next = 0
        self.state = robot_state(env)
        self.window: list[deque[tuple[F32, int, float]]] = []

    def begin(self, start: Start) -> None:
        self.state = robot_state(self.env)
        self.window = [deque() for _ in range(self.env.cfg.num_robots)]

    def step(self, step: Step) -> None:
        after = robot_state(self.env)
        for rs in step.robots:
            window = self.window[rs.robot]
            window.append((self.state[rs.robot], rs.action, rs.reward))
            if len(window) == self.n or rs.ends_episode:
                self._emit(window, after[rs.robot], rs, flush=rs.ends_episode)
        self.state = after

    def _emit(self, window: deque[tuple[F32, int, float]], after: F32, rs: RobotStep,
              flush: bool) -> None:  # fmt: skip
        while window:
            ret = sum(self.gamma**k * r for k, (_, _, r) in enumerate(window))
            bootstrap = 0.0 if rs.terminal else self.gamma ** len(window)
            s, a, _ = window.popleft()
            k = self.next
            self.s[k], self.a[k], self.r[k], self.s_next[k] = s, a, ret, after
            self.discount[k] = bootstrap
            self.next, self.size = (k + 1) % self.capacity, min(self.size + 1, self.capacity)
            if not flush:
                return

    def end(self, episode: EpisodeEnd) -> None:
        """The last step already flushed every window."""

    def sample(self, rows: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        k = rng.integers(0, self.size, size=rows)
        parts = (self.s[k], self.a[k], self.r[k], self.s_next[k], self.discount[k])
        return tuple(torch.from_numpy(p) for p in parts)


class StateLearner:
    """The MLP's online and target networks, Adam, and the double-DQN update."""

    def __init__(self, cfg: LearnerConfig, features: int) -> None:
        torch.manual_seed(cfg.seed)
        self.cfg = cfg
        self.online, self.target = mlp(features), mlp(features)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.learning_rate)
        self.updates = 0

    def update(self, s: torch.Tensor, a: torch.Tensor, r: torch.Tensor, s_next: torch.Tensor,
               discount: torch.Tensor) -> float:  # fmt: skip
        q_sa = q_taken(self.online(s), a)
        with torch.no_grad():
            y = double_dqn_target(r, discount, self.online(s_next), self.target(s_next))
        loss, _ = td_loss(q_sa, y, self.cfg.loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        if self.cfg.max_grad_norm > 0:
            nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.max_grad_norm)
        self.optimizer.step()
        self.updates += 1
        if self.cfg.target_tau > 0:
            soft_update(self.online, self.target, self.cfg.target_tau)  # type: ignore[arg-type]
        elif self.updates % self.cfg.target_sync_updates == 0:
            sync_target(self.online, self.target)  # type: ignore[arg-type]
        return float(loss)


class StateTrainer:
    """The local trainer's loop (:class:`services.local.Trainer`) for the state-based agent."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.env = MultiRobotEnv(config.world, config.reward)
        self.env.reset(seed=config.world.seed)
        lc = config.learner
        self.replay = NStepReplay(self.env, config.replay.capacity_transitions, lc.n_step, lc.gamma)
        self.learner = StateLearner(lc, self.replay.s.shape[1])
        self.rng = np.random.default_rng(lc.seed)
        self.record = RunRecord(config, fresh=True, incarnation=new_incarnation())
        self.rollout = Rollout(
            self.env, StatePolicy(self.env, self.learner.online, self.rng), [self.replay],
            "lz4", seed_of=lambda k: config.world.seed + k,
        )  # fmt: skip

    def run(self, max_env_steps: int | None, max_seconds: float | None) -> tuple[int, float]:
        """Train for the budget; returns the env steps made and the seconds they took."""
        cfg, start = self.config, time.monotonic()
        credit, episodes = 0.0, 0
        try:
            while max_env_steps is None or self.rollout.counters.env_steps < max_env_steps:
                if max_seconds is not None and time.monotonic() - start >= max_seconds:
                    break
                steps = self.rollout.counters.env_steps
                eps = epsilon(cfg.exploration, steps)
                episode = self.rollout.step(eps)
                if self.replay.size >= cfg.replay.min_size_transitions:
                    credit += cfg.learner.updates_per_env_step
                    while credit >= 1.0:
                        batch = self.replay.sample(cfg.learner.batch_size, self.rng)
                        self.learner.update(*batch)
                        credit -= 1.0
                if episode is not None:
                    episodes += 1
                    elapsed = time.monotonic() - start
                    self.record.episode(EpisodeRow(episodes, episode, elapsed, eps))
        finally:
            self.record.close()
            self.env.close()
        return self.rollout.counters.env_steps, time.monotonic() - start
