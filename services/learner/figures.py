"""What the learner service measures of its training, for its status and ``learner.jsonl``.

The loss and mean Q of the latest update (the viewer shows them), the update rate (the status's
since this process started, each ``learner.jsonl`` row's since the row before, as the local
trainer's rows have it), the replay's size and env steps as it last published them, and the
policy lag of the trained rows (:mod:`common.policy_lag`), in versions and seconds: each
:data:`~services.learner.update.LOG_EVERY` applied updates a row of ``learner.jsonl`` holds the
window's mean loss and mean Q (:class:`~services.learner.update.LossWindow`) and its lag, and the
status the lag of the latest window that measured any.

Example::

    figures = Figures(learner.updates)
    figures.trained(result, batch.versions, version)   # after each applied update
    if figures.window.due:
        keeper.learner_row(figures.row(learner, version, bad_samples))
"""

from __future__ import annotations

import time

import numpy as np
import numpy.typing as npt

from common.policy_lag import LagFigures, PolicyLag
from common.run_record import LearnerRow
from common.wire import LearnerStatus
from services.learner.update import Learner, LossWindow, UpdateResult, WindowRate


class Figures:
    """The learner's running figures; :meth:`status` and :meth:`row` put them into messages."""

    def __init__(self, updates: int) -> None:
        self.started = time.monotonic()
        self.start_updates = updates
        self.recent = (0.0, 0.0)  # loss and mean Q of the last update, for the viewer
        # the replay's size and env steps (inserted / robots) as last published; None: not yet
        self.replay: tuple[int | None, int | None] = (None, None)
        self.lag = PolicyLag()
        self.lag_figures = LagFigures(rows=0, timed=0)  # the latest window that measured any
        self.window = LossWindow()  # since the last learner.jsonl row, across reopens
        self.row_rate = WindowRate(self.started, updates)  # likewise

    def updates_per_s(self, updates: int) -> float:
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return (updates - self.start_updates) / elapsed

    def trained(self, result: UpdateResult, versions: npt.NDArray[np.int32], version: int) -> None:
        """An applied update, at weights ``version``, of rows acted on at ``versions``."""
        self.lag.observe(versions, version, time.monotonic())
        self.recent = (result.loss, result.mean_q)

    def row(self, learner: Learner, version: int, bad_samples: int) -> LearnerRow:
        """A line of ``learner.jsonl``: the mean loss and mean Q, the policy lag of the updates
        since the last one, and the replay's size and env steps as last published."""
        figures = self.lag.window()
        if figures.rows:
            self.lag_figures = figures
        lag = figures.known()
        size, steps = self.replay
        loss, mean_q = self.window.take()
        return LearnerRow(
            update=learner.updates, loss=loss, mean_q=mean_q, replay_size=size,
            global_step=steps,
            updates_per_s=round(self.row_rate.read(learner.updates, time.monotonic()), 3),
            weights_version=version,
            lag_versions_mean=lag.get("lag_versions_mean"),
            lag_versions_p50=lag.get("lag_versions_p50"),
            lag_versions_p95=lag.get("lag_versions_p95"), lag_s_mean=lag.get("lag_s_mean"),
            lag_s_p50=lag.get("lag_s_p50"), lag_s_p95=lag.get("lag_s_p95"),
            skipped_updates=learner.skipped_updates, bad_samples=bad_samples,
        )  # fmt: skip

    def status(
        self,
        learner: Learner,
        version: int,
        episodes: int,
        bad_samples: int,
        rejected: dict[str, int],
        sessions_reopened: int,
        disk: tuple[str, int],
    ) -> LearnerStatus:
        """The learner's status; ``disk`` is what a full disk keeps from being written and the
        bytes free on the run folder's disk."""
        lag = self.lag_figures
        return LearnerStatus(
            updates=learner.updates, weights_version=version,
            updates_per_s=self.updates_per_s(learner.updates),
            episodes=episodes, loss=self.recent[0], mean_q=self.recent[1],
            lag_versions_mean=lag.lag_versions_mean, lag_versions_p95=lag.lag_versions_p95,
            lag_s_mean=lag.lag_s_mean, lag_s_p95=lag.lag_s_p95,
            skipped_updates=learner.skipped_updates, bad_samples=bad_samples,
            rejected=rejected, precision=learner.precision.describe(),
            sessions_reopened=sessions_reopened, disk_full=disk[0], free_bytes=disk[1],
        )  # fmt: skip
