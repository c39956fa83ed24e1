"""``tfd train --local``: the whole of Algorithm 1 in one process.

The simulator, the frame-once experience store of the replay service and the learner, stepped in
turn: act epsilon-greedily on each robot's stacks, store each robot's transition (frames
compressed once), and make ``updates_per_env_step`` gradient steps per environment step once the
store holds ``min_size_transitions``. It is the reference the distributed system is measured
against, and the debugging mode.

Run record in ``<root_dir>/<run>/``: ``config.toml`` (resolved), ``episodes.jsonl`` (one line per
finished episode), ``learner.jsonl`` (loss, mean Q, updates/s, replay size), the same figures in
a TensorBoard event file (:mod:`common.run_record`), ``checkpoint.safetensors`` and the one
before it. A run that finds a checkpoint in its folder resumes from the newest that
verifies (counters and networks; the store is filled anew); both logs are only appended to, and
episodes are numbered on from the last line of ``episodes.jsonl``.

An update with a non-finite loss or gradient is skipped as in the learner service
(:mod:`services.learner.update`): no priorities for its rows, counted in ``learner.jsonl``
(``skipped_updates``) and in the progress lines; ``learner.max_bad_updates`` of them in a row
stop the run with :class:`~services.learner.update.BadUpdatesError` and no new checkpoint.
"""

from __future__ import annotations

import functools
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from types import FrameType
from typing import TextIO

import numpy as np

from common.batch import to_batch
from common.config import Config
from common.exploration import epsilon
from common.run_record import EpisodeRow, LearnerRow, RunRecord, new_incarnation
from common.seeds import episode_seed
from common.wire import EpisodeEnd
from services.actor.env import MultiRobotEnv
from services.actor.policy import assemble_policy
from services.actor.rollout import Rollout, Start, Step
from services.learner import checkpoint
from services.learner.checkpoint import CheckpointError
from services.learner.start import resume_run
from services.learner.update import (
    BadUpdatesError,
    Learner,
    LossWindow,
    WindowRate,
    stop_message,
    train_step,
)
from services.replay.sampler import Sampler, draw, make_sampler
from services.replay.storage import FrameStore

PROGRESS_EVERY_S = 10.0


class StoreSink:
    """A rollout sink: every robot's transition into the store (one stream per robot) and its
    position into the sampler."""

    def __init__(self, store: FrameStore, sampler: Sampler) -> None:
        self.store = store
        self.sampler = sampler

    def begin(self, start: Start) -> None:
        for robot, (top, fpv) in enumerate(start.frames):
            self.store.begin_episode(robot, top, fpv)

    def step(self, step: Step) -> None:
        for robot_step in step.robots:
            tid = self.store.append(robot_step.robot, robot_step)
            self.sampler.insert(tid % self.store.capacity)

    def end(self, episode: EpisodeEnd) -> None:
        """The store ends a stream with its terminal or truncated step."""


@dataclass
class TrainingCounters:
    global_step: int = 0  # environment steps (of all robots together)
    episodes: int = 0
    elapsed_s: float = 0.0  # training time over all resumed sessions


class Trainer:
    """One process, one simulator, one store, one learner."""

    def __init__(self, config: Config, fresh: bool = False, out: TextIO = sys.stderr) -> None:
        self.config = config
        self.out = out
        self.env = MultiRobotEnv(config.world, config.reward)
        self.record = RunRecord(config, fresh, new_incarnation())
        self.store = FrameStore(config.replay.capacity_transitions, config.world.frame_stack)
        self.sampler = make_sampler(config.replay)
        self.learner = Learner(config.learner, seed=config.learner.seed)
        self.rng = np.random.default_rng(config.learner.seed)
        self.counters = self._resume()
        policy = assemble_policy(  # acting with the network it trains, as it trains it
            self.learner.online, self.rng, {config.world.num_robots}, self.learner.cfg.precision
        ).policy
        self.rollout = Rollout(
            self.env, policy, [StoreSink(self.store, self.sampler)], config.replay.codec,
            seed_of=lambda k: episode_seed(config.world.seed, k),
            first_episode=self.counters.episodes, first_env_step=self.counters.global_step,
        )  # fmt: skip
        self.recent = deque[bool](maxlen=100)
        self._stop = False
        self._progress_updates = self.learner.updates
        self.window = LossWindow()  # the loss and mean Q since the last learner.jsonl row
        self.row_rate = WindowRate(time.monotonic(), self.learner.updates)  # likewise

    def _resume(self) -> TrainingCounters:
        """Counters (and networks) from the newest checkpoint that verifies; episodes numbered
        on from the record (:func:`~services.learner.start.resume_run`)."""
        start = resume_run(self.learner, self.record, lambda line: print(line, file=self.out))
        if start.path is None:
            return TrainingCounters(episodes=start.episodes)
        saved = start.counters
        print(f"resumed {start.path} at update {self.learner.updates}", file=self.out)
        return TrainingCounters(
            int(saved.get("global_step", 0)), start.episodes, float(saved.get("elapsed_s", 0.0))
        )

    def _request_stop(self, signum: int, frame: FrameType | None) -> None:
        self._stop = True

    def run(
        self, max_env_steps: int | None = None, max_seconds: float | None = None
    ) -> TrainingCounters:
        """Train until a budget is spent or SIGTERM/SIGINT; ends with a checkpoint.

        Raises:
            BadUpdatesError: ``learner.max_bad_updates`` updates in a row were skipped; no
                checkpoint is written (the message names the last good one).
        """
        previous = signal.signal(signal.SIGTERM, self._request_stop)
        failed = False
        try:
            return self._loop(max_env_steps, max_seconds)
        except KeyboardInterrupt:
            return self.counters
        except BadUpdatesError as exc:
            failed = True
            path = self.record.paths.checkpoint
            raise BadUpdatesError(stop_message(exc, path, path.exists())) from exc
        finally:
            signal.signal(signal.SIGTERM, previous)
            if not failed:
                self.save()
            self.env.close()
            self.record.close()

    def save(self) -> bool:
        """Write a checkpoint; False (said on ``out``) when the weights are not finite and none
        was written."""
        c = self.counters
        counters = {"global_step": c.global_step, "episodes": c.episodes, "elapsed_s": c.elapsed_s}
        try:
            checkpoint.save_run(self.record.paths, self.learner, counters, self.config)
        except CheckpointError as exc:
            print(f"checkpoint not written: {exc}", file=self.out)
            return False
        return True

    def _loop(self, max_env_steps: int | None, max_seconds: float | None) -> TrainingCounters:
        cfg, c = self.config, self.counters
        start = time.monotonic()
        base_elapsed, base_steps = c.elapsed_s, c.global_step
        last_progress = last_checkpoint = start
        credit = 0.0
        self.rollout.begin()
        while not self._stop:
            now = time.monotonic()
            c.elapsed_s = base_elapsed + now - start
            if max_env_steps is not None and c.global_step - base_steps >= max_env_steps:
                break
            if max_seconds is not None and now - start >= max_seconds:
                break
            eps = epsilon(cfg.exploration, c.global_step)
            episode = self.rollout.step(eps)
            c.global_step = self.rollout.counters.env_steps
            if self.store.size >= cfg.replay.min_size_transitions:
                credit += cfg.learner.updates_per_env_step
                while credit >= 1.0:
                    self._update()
                    credit -= 1.0
            if episode is not None:
                self._end_episode(episode, eps)
            if now - last_checkpoint >= cfg.learner.checkpoint_interval_s:
                self.save()
                last_checkpoint = now
            if now - last_progress >= PROGRESS_EVERY_S:
                self._progress(eps, now - start, c.global_step - base_steps, now - last_progress)
                last_progress = now
        return c

    def _update(self) -> None:
        cfg = self.config
        lc = cfg.learner
        sample, positions = draw(
            self.store, self.sampler, self.rng, lc.batch_size, lc.n_step, lc.gamma
        )
        batch = to_batch(sample, cfg.learner.gamma, cfg.world.image_px, cfg.replay.codec)
        set_priorities = functools.partial(self.sampler.update, positions)
        if train_step(self.learner, batch, self.window, set_priorities) is None:
            return
        if self.window.due:
            loss, mean_q = self.window.take()
            rate = self.row_rate.read(self.learner.updates, time.monotonic())
            self.record.learner(
                LearnerRow(
                    update=self.learner.updates, global_step=self.counters.global_step,
                    loss=loss, mean_q=mean_q,
                    updates_per_s=round(rate, 3),
                    time=round(self.counters.elapsed_s, 2),
                    skipped_updates=self.learner.skipped_updates, replay_size=self.store.size,
                )
            )  # fmt: skip

    def _end_episode(self, episode: EpisodeEnd, eps: float) -> None:
        c = self.counters
        self.recent.append(episode.success)
        c.episodes += 1
        self.record.episode(EpisodeRow(c.episodes, episode, c.elapsed_s, eps))

    def _progress(self, eps: float, seconds: float, steps: int, interval: float) -> None:
        c = self.counters
        wins = sum(self.recent)
        rate = (self.learner.updates - self._progress_updates) / max(interval, 1e-9)
        self._progress_updates = self.learner.updates
        skipped = self.learner.skipped_updates
        print(
            f"[{c.elapsed_s:7.0f}s] episodes {c.episodes}  successes in last {len(self.recent)}: "
            f"{wins}  env steps {c.global_step} ({steps / max(seconds, 1e-9):.1f}/s)  "
            f"updates {self.learner.updates} ({rate:.1f}/s)"
            + (f"  skipped {skipped}" if skipped else "")
            + f"  eps {eps:.3f}  "
            f"replay {self.store.size}",
            file=self.out,
            flush=True,
        )
