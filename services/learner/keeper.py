"""What the learner service writes into its run folder, and what it says when a full disk
refuses it: the rows of ``learner.jsonl`` and ``episodes.jsonl`` (:mod:`common.run_record`)
and the checkpoint (:func:`~services.learner.checkpoint.save_run`).

Episodes arrive on Zenoh's threads and wait in a bounded queue (:data:`EPISODE_QUEUE`; one
that finds it full is refused by the caller) until the training loop writes them, so no Zenoh
thread waits on a file. A write that a full disk refuses (:mod:`common.diskspace`) is named in
the status (``disk_full``) and the log, and training goes on: a checkpoint is tried again at
its interval, held-back record rows and the weights ceiling at most once a
:data:`DISK_RETRY_S` (:meth:`RecordKeeper.retry`), so the status clears once space is back.

Example::

    keeper = RecordKeeper(config, incarnation)
    keeper.queue_episode(episode)          # a Zenoh thread; False: the queue is full
    keeper.drain_episodes(started)         # the training loop
    keeper.save(learner, config, version)  # False: not written (logged)
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections.abc import Callable
from pathlib import Path

from common.config import Config
from common.diskspace import DiskState, is_disk_full
from common.run_record import EpisodeRow, LearnerRow, RunRecord
from common.wire import EpisodeEnd
from services.learner import checkpoint
from services.learner.checkpoint import CheckpointError
from services.learner.update import Learner

log = logging.getLogger("tfd.learner")
EPISODE_QUEUE = 10_000  # episode messages waiting to be written; more are dropped (counted)
DISK_RETRY_S = 1.0  # a full disk: how often the held-back writes are tried again


class DiskReport:
    """The learner's :class:`~common.diskspace.DiskState`, said in its log with the bytes free
    on the run folder's disk."""

    def __init__(self, folder: Path) -> None:
        self.state = DiskState()
        self.folder = folder

    def failed(self, what: str) -> None:
        self.state.say_failed(log, time.monotonic(), what, self.folder)

    def written(self, what: str) -> None:
        self.state.say_written(log, time.monotonic(), what)


class RecordKeeper:
    """The learner's run record, its episode queue and its checkpoints."""

    def __init__(self, config: Config, incarnation: int) -> None:
        self.record = RunRecord(config, fresh=False, incarnation=incarnation)
        self.incarnation = incarnation
        self.disk = DiskReport(self.record.dir)
        if not self.record.config_written:
            self.disk.failed("config")
        self.episodes = 0  # recorded in the run, this process's and those before
        self._queue: queue.Queue[EpisodeEnd] = queue.Queue(maxsize=EPISODE_QUEUE)
        self._retried = -math.inf

    def recorded(self, written: bool) -> None:
        """A record row was written, or (False) a full disk refused it."""
        if written:
            self.disk.written("record")
        else:
            self.disk.failed("record")

    def learner_row(self, row: LearnerRow) -> None:
        self.recorded(self.record.learner(row))

    def queue_episode(self, episode: EpisodeEnd) -> bool:
        """Queue an episode to be written (any thread); False when the queue is full."""
        try:
            self._queue.put_nowait(episode)
        except queue.Full:
            return False
        return True

    def drain_episodes(self, started: float) -> None:
        """Write the queued episodes, numbered on, timed from ``started`` (monotonic)."""
        while True:
            try:
                ep = self._queue.get_nowait()
            except queue.Empty:
                return
            self.episodes += 1
            elapsed = time.monotonic() - started
            self.recorded(self.record.episode(EpisodeRow(self.episodes, ep, elapsed)))

    def save(self, learner: Learner, config: Config, version: int) -> bool:
        """Write a checkpoint; False (logged) when the weights are not finite and none was
        written (:func:`checkpoint.save`), or when the disk refused it."""
        counters = {
            "episodes": self.episodes, "weights_version": version,
            "incarnation": self.incarnation,
        }  # fmt: skip
        try:
            checkpoint.save_run(self.record.paths, learner, counters, config)
        except CheckpointError as exc:
            log.error("%s", exc)
            return False
        except OSError as exc:
            if is_disk_full(exc):
                self.disk.failed("checkpoint")
            else:
                log.error("checkpoint not written (%s); trying again at the next", exc)
            return False
        self.disk.written("checkpoint")
        return True

    def retry(self, reserve_next: Callable[[], bool]) -> None:
        """On a full disk, at most once a :data:`DISK_RETRY_S`: write the record rows held
        back, and (``reserve_next``) the weights ceiling for the next publication."""
        full, now = self.disk.state.full, time.monotonic()
        if not full or now - self._retried < DISK_RETRY_S:
            return
        self._retried = now
        if "record" in full:
            self.recorded(self.record.flush())
        if "weights version" in full:
            reserve_next()
