"""``tfd train --local``: the whole of Algorithm 1 in one process.

The simulator, the frame-once experience store of the replay service and the learner, stepped in
turn: act epsilon-greedily on each robot's stacks, store each robot's transition (frames
compressed once), and make ``updates_per_env_step`` gradient steps per environment step once the
store holds ``min_size_transitions``. It is the reference the distributed system is measured
against, and the debugging mode.

Run record in ``<root_dir>/<run>/``: ``config.toml`` (resolved), ``episodes.jsonl`` (one line per
finished episode), ``learner.jsonl`` (loss, mean Q, updates/s), ``checkpoint.safetensors``. A run
that finds a checkpoint in its folder resumes from it (counters and networks; the store is filled
anew).
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from types import FrameType
from typing import Any, TextIO

import numpy as np

from common.batch import decode
from common.codec import compress
from common.config import Config, to_toml
from common.exploration import epsilon, epsilon_greedy
from common.framestack import RobotStacks
from services.actor.env import MultiRobotEnv, Obs
from services.learner import checkpoint
from services.learner.record import RunRecord
from services.learner.update import Learner
from services.replay.sampler import PrioritizedSampler, UniformSampler
from services.replay.storage import FrameStore

PROGRESS_EVERY_S = 10.0
LEARNER_LOG_EVERY = 100  # updates


@dataclass
class EpisodeTally:
    score: float = 0.0  # sum of all robots' rewards
    steps: int = 0


@dataclass
class Counters:
    global_step: int = 0  # environment steps (of all robots together)
    episodes: int = 0
    elapsed_s: float = 0.0  # training time over all resumed sessions


class Trainer:
    """One process, one simulator, one store, one learner."""

    def __init__(self, config: Config, fresh: bool = False, out: TextIO = sys.stderr) -> None:
        self.config = config
        self.out = out
        self.env = MultiRobotEnv(config.world, config.reward)
        self.record = RunRecord(config, fresh)
        self.store = FrameStore(config.replay.capacity_transitions, config.world.frame_stack)
        rc = config.replay
        self.sampler: UniformSampler | PrioritizedSampler = (
            PrioritizedSampler(
                rc.capacity_transitions, rc.priority_alpha, rc.priority_beta, rc.priority_eps
            )
            if rc.sampler == "prioritized"
            else UniformSampler()
        )
        self.learner = Learner(config.learner, seed=config.learner.seed)
        self.rng = np.random.default_rng(config.learner.seed)
        self.counters = Counters()
        if self.record.checkpoint.exists():
            saved = checkpoint.load(self.record.checkpoint, self.learner)
            self.counters = Counters(
                int(saved.get("global_step", 0)),
                int(saved.get("episodes", 0)),
                float(saved.get("elapsed_s", 0.0)),
            )
            self.record.trim(self.counters.episodes, self.learner.updates)
            print(f"resumed {self.record.checkpoint} at update {self.learner.updates}", file=out)
        self.recent = deque[bool](maxlen=100)
        self._stop = False
        self._progress_updates = self.learner.updates
        self._losses: list[float] = []
        self._mean_qs: list[float] = []
        self._last_log = time.monotonic()

    def _compress(self, frame: np.ndarray) -> bytes:
        return compress(frame, self.config.replay.codec)

    def _begin_episode(self, obs: dict[str, Obs], stacks: RobotStacks) -> None:
        stacks.reset(obs)
        for i, a in enumerate(self.env.possible_agents):
            self.store.begin_episode(
                i, self._compress(obs[a]["top"]), self._compress(obs[a]["fpv"])
            )

    def _request_stop(self, signum: int, frame: FrameType | None) -> None:
        self._stop = True

    def run(self, max_env_steps: int | None = None, max_seconds: float | None = None) -> Counters:
        """Train until a budget is spent or SIGTERM/SIGINT; always ends with a checkpoint."""
        previous = signal.signal(signal.SIGTERM, self._request_stop)
        try:
            return self._loop(max_env_steps, max_seconds)
        except KeyboardInterrupt:
            return self.counters
        finally:
            signal.signal(signal.SIGTERM, previous)
            self.save()
            self.env.close()
            self.record.close()

    def save(self) -> None:
        c = self.counters
        counters = {"global_step": c.global_step, "episodes": c.episodes, "elapsed_s": c.elapsed_s}
        checkpoint.save(self.record.checkpoint, self.learner, counters, to_toml(self.config))

    def _loop(self, max_env_steps: int | None, max_seconds: float | None) -> Counters:
        cfg, env, c = self.config, self.env, self.counters
        stacks = RobotStacks(env.possible_agents, cfg.world.frame_stack)
        obs, _ = env.reset(seed=cfg.world.seed + c.episodes)
        self._begin_episode(obs, stacks)
        start = time.monotonic()
        base_elapsed, base_steps = c.elapsed_s, c.global_step
        last_progress = last_checkpoint = start
        episode = EpisodeTally()
        credit = 0.0
        while not self._stop:
            now = time.monotonic()
            c.elapsed_s = base_elapsed + now - start
            if max_env_steps is not None and c.global_step - base_steps >= max_env_steps:
                break
            if max_seconds is not None and now - start >= max_seconds:
                break
            eps = epsilon(cfg.exploration, c.global_step)
            infos = self._act_and_store(stacks, eps, episode)
            if self.store.size >= cfg.replay.min_size_transitions:
                credit += cfg.learner.updates_per_env_step
                while credit >= 1.0:
                    self._update()
                    credit -= 1.0
            if not env.agents:
                self._end_episode(episode, infos, eps)
                episode = EpisodeTally()
                obs, _ = env.reset(seed=cfg.world.seed + c.episodes)
                self._begin_episode(obs, stacks)
            if now - last_checkpoint >= cfg.learner.checkpoint_interval_s:
                self.save()
                last_checkpoint = now
            if now - last_progress >= PROGRESS_EVERY_S:
                self._progress(eps, now - start, c.global_step - base_steps, now - last_progress)
                last_progress = now
        return c

    def _act_and_store(
        self, stacks: RobotStacks, eps: float, episode: EpisodeTally
    ) -> dict[str, dict[str, Any]]:
        """One epsilon-greedy step of every robot; each transition into the store."""
        agents = self.env.possible_agents
        top, fpv = stacks.batch()  # [R, 4, 64, 64] each
        greedy = eps < 1.0
        q = self.learner.q_values(top, fpv) if greedy else np.zeros((len(agents), 3), np.float32)
        actions = epsilon_greedy(q, eps, self.rng)
        step = {a: int(actions[i]) for i, a in enumerate(agents)}
        obs, rewards, terms, truncs, infos = self.env.step(step)
        for i, a in enumerate(agents):
            top_blob, fpv_blob = self._compress(obs[a]["top"]), self._compress(obs[a]["fpv"])
            tid = self.store.append(i, top_blob, fpv_blob, step[a], rewards[a], terms[a], truncs[a])
            self.sampler.insert(tid % self.store.capacity)
        stacks.push(obs)
        self.counters.global_step += 1
        episode.steps += 1
        episode.score += sum(rewards.values())
        return infos

    def _update(self) -> None:
        cfg = self.config
        positions, weights = self.sampler.sample(self.rng, cfg.learner.batch_size, self.store.size)
        n, gamma = cfg.learner.n_step, cfg.learner.gamma
        if n == 1:
            sample = self.store.gather(positions)
        else:
            sample = self.store.gather_n_step(positions, n, gamma)
        sample = dataclasses.replace(sample, weights=weights)
        batch = decode(sample, cfg.learner.gamma, cfg.world.image_px, cfg.replay.codec)
        result = self.learner.update(batch)
        self.sampler.update(positions, result.td_error)
        self._losses.append(result.loss)
        self._mean_qs.append(result.mean_q)
        if len(self._losses) >= LEARNER_LOG_EVERY:
            now = time.monotonic()
            updates = self.learner.updates
            self.record.learner({
                "update": updates, "global_step": self.counters.global_step,
                "loss": float(np.mean(self._losses)), "mean_q": float(np.mean(self._mean_qs)),
                "updates_per_s": round(LEARNER_LOG_EVERY / max(now - self._last_log, 1e-9), 3),
                "time": round(self.counters.elapsed_s, 2),
            })  # fmt: skip
            self._losses.clear()
            self._mean_qs.clear()
            self._last_log = now

    def _end_episode(
        self, episode: EpisodeTally, infos: dict[str, dict[str, Any]], eps: float
    ) -> None:
        c = self.counters
        first = infos[self.env.possible_agents[0]]
        success = bool(first["success"])
        self.recent.append(success)
        c.episodes += 1
        self.record.episode({
            "episode": c.episodes, "actor": 0, "robots": len(infos),
            "score": round(episode.score, 4),
            "success": success, "collisions": first["collisions"], "steps": episode.steps,
            "global_step": c.global_step, "epsilon": round(eps, 4), "time": round(c.elapsed_s, 2),
        })  # fmt: skip

    def _progress(self, eps: float, seconds: float, steps: int, interval: float) -> None:
        c = self.counters
        wins = sum(self.recent)
        rate = (self.learner.updates - self._progress_updates) / max(interval, 1e-9)
        self._progress_updates = self.learner.updates
        print(
            f"[{c.elapsed_s:7.0f}s] episodes {c.episodes}  successes in last {len(self.recent)}: "
            f"{wins}  env steps {c.global_step} ({steps / max(seconds, 1e-9):.1f}/s)  "
            f"updates {self.learner.updates} ({rate:.1f}/s)  eps {eps:.3f}  "
            f"replay {self.store.size}",
            file=self.out,
            flush=True,
        )
