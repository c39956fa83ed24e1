"""The learner service: the only learner module that imports Zenoh. It owns the session, its
declares and handlers, and wires them onto the learner's parts, which reach the replay and the
actors only through the :mod:`common.bus` clients it hands them.

Batches come from the replay through a :class:`~common.bus.Prefetcher` (queries in flight,
decompression on its threads: :mod:`services.learner.sampling`); each update's TD errors go back
as priorities when the replay is prioritised; weights are published every
``publish_every_updates`` (safetensors bytes with a version; float32 on ``weights``, bfloat16 on
``weights/bf16`` for actors acting in bf16, each while subscribed, :class:`~common.bus.WeightsOut`)
and answered in float32 on ``weights/latest`` for late joiners
(:mod:`services.learner.publications`); the target syncs every ``target_sync_updates``; a
checkpoint is written every ``checkpoint_interval_s`` and on SIGTERM and resumed at start (the
newest that verifies, else the one before: :mod:`services.learner.start`). Versions never go
back across restarts (:func:`~services.learner.versions.first_version`) and every message
carries this process's ``incarnation``; a version is made durable
(:mod:`services.learner.versions`) before it is published, so a restart starts above every
version ever published. ``learner.jsonl`` (with the replay's size and env steps from its
published stats) and ``episodes.jsonl`` (from the actors' episode telemetry) are written to the
run record, and into its TensorBoard event file (:mod:`common.run_record`,
:mod:`services.learner.keeper`). The time of every publication is kept, so the policy lag of
the trained rows (:mod:`common.policy_lag`) is measured in versions and seconds; each window's
figures go into ``learner.jsonl`` and the latest measured into the status
(:mod:`services.learner.figures`).

Nothing a peer sends ends the learner: an episode message that fails validation is refused
(:meth:`~common.service.ServiceNode.decode`, ``rejected`` in the status), and one that finds
the bounded episode queue (:data:`~services.learner.keeper.EPISODE_QUEUE`) full is dropped and
counted there too; a sample reply that fails to decode or holds a frame that does not decompress
is skipped (``bad_samples``); an update with a non-finite loss or gradient is skipped
(``skipped_updates``, neither published nor checkpointed) and ``learner.max_bad_updates`` of them
in a row stop the learner without a checkpoint, so the last good one stays
(:mod:`services.learner.update`).

Nor does a full disk (:mod:`common.diskspace`): a checkpoint, a record row or the weights
ceiling that cannot be written is named in the status (``disk_full``) and the log, training goes
on, and the write is tried again (the next checkpoint, row or publication). A version whose
ceiling cannot be written is not published: the actors keep the weights they hold.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import queue
import threading
import time

import zenoh

from common.bus import Prefetcher, ReplayClient, WeightsOut
from common.config import Config, to_toml
from common.diskspace import free_bytes
from common.run_record import LearnerRow, new_incarnation
from common.service import Outcome, Served, ServiceNode, SoleServiceError, refuse_second
from common.wire import LATEST_DTYPE, EpisodeEnd, LearnerStatus, ReplayStatus, RunConfigText, encode
from services.learner.figures import Figures
from services.learner.keeper import RecordKeeper
from services.learner.publications import Publications
from services.learner.sampling import Sampling
from services.learner.start import first_weights_version, resume_run
from services.learner.update import BadUpdatesError, Learner, stop_message, train_step

log = logging.getLogger("tfd.learner")
MAX_SHOWN = 40  # characters of a refused weights/latest parameter that its count shows


class LearnerNode(ServiceNode):
    """One learner: its :class:`~services.learner.update.Learner`, the run folder's writes
    (:attr:`keeper`), its weights versions (:attr:`weights`), its figures and its samples."""

    def __init__(self, config: Config, stop: threading.Event | None = None) -> None:
        super().__init__(config, "learner", stop=stop)
        self.learner = Learner(config.learner, seed=config.learner.seed)
        self.incarnation = new_incarnation()
        self.keeper = RecordKeeper(config, self.incarnation)
        record, every = self.keeper.record, config.learner.publish_every_updates
        start = resume_run(self.learner, record, lambda line: log.warning("%s", line))
        self.keeper.episodes = start.episodes
        ceiling, version = first_weights_version(self.learner, record, start, every)
        source = f"resumed {start.path}" if start.path is not None else "no checkpoint to resume"
        log.info(
            "%s: update %d, episode %d, weights version %d",
            source, self.learner.updates, start.episodes, version,
        )  # fmt: skip
        self.figures = Figures(self.learner.updates)
        self.weights = Publications(
            self.learner, self.incarnation, version, ceiling, record.paths,
            self.keeper.disk, self.figures.lag,
        )  # fmt: skip
        self.sampling = Sampling(log, self.keys)
        self._max_updates: int | None = None  # serve()'s
        self._done = 0  # updates serve() applied
        self._failed: BadUpdatesError | None = None
        self._weights_pub: WeightsOut | None = None  # of the session open now
        self._session_parts: tuple[ReplayClient, Prefetcher] | None = None
        # the last checkpoint's time: the node's, so that sessions reopened more often than
        # checkpoint_interval_s (a flaky link) still checkpoint on time
        self._checkpointed_at = time.monotonic()

    def save(self) -> bool:
        """Write a checkpoint; False (logged) when none was written
        (:meth:`~services.learner.keeper.RecordKeeper.save`)."""
        return self.keeper.save(self.learner, self.config, self.weights.version)

    def status(self) -> LearnerStatus:
        disk = self.keeper.disk
        return self.figures.status(
            self.learner, self.weights.version, self.keeper.episodes,
            self.sampling.bad_samples, self.rejected.counts(), self.sessions_reopened,
            (disk.state.full, free_bytes(disk.folder)),
        )  # fmt: skip

    def on_latest(self, query: zenoh.Query) -> None:
        """``weights/latest``: the newest weights, in bfloat16 for an ask with ``dtype=bf16``
        once a publication made them (else float32, which a bf16 actor takes too). Another
        dtype is refused, counted, unanswered; nothing is answered while the version is not
        durable (:meth:`~services.learner.publications.Publications.reply`)."""
        with query:
            dtype = query.parameters.get(LATEST_DTYPE)
            if dtype not in (None, "bf16", "float32"):
                why = f"{LATEST_DTYPE}={dtype[:MAX_SHOWN]!r}: not bf16 or float32"
                self.rejected.count(self.keys.weights_latest, why)
                return
            if (reply := self.weights.reply(dtype)) is not None:
                query.reply(self.keys.weights_latest, reply)

    def on_config(self, query: zenoh.Query) -> None:
        """The run's resolved configuration, for a host that joins (``tfd join``)."""
        with query:
            query.reply(self.keys.config, self._config_reply)

    def on_episode(self, sample: zenoh.Sample) -> None:
        """An actor's finished episode (on Zenoh's thread): checked, then queued for the
        training loop to write; refused when invalid or when the queue is full."""
        key = str(sample.key_expr)
        ep = self.decode(key, sample.payload.to_bytes(), EpisodeEnd)
        if ep is not None and not self.keeper.queue_episode(ep):
            self.rejected.count(key, "episode queue full")

    def on_replay_stats(self, sample: zenoh.Sample) -> None:
        """The replay's published figures (on Zenoh's thread): its size and env steps for the
        record; a message that fails validation is refused and counted."""
        msg = self.decode(str(sample.key_expr), sample.payload.to_bytes(), ReplayStatus)
        if msg is not None:
            self.figures.replay = (msg.size, msg.inserted // self.config.world.num_robots)

    def serve(self, max_updates: int | None = None) -> Served:
        """Train until ``max_updates`` more updates, SIGTERM or Ctrl-C, then checkpoint
        (:meth:`~common.service.ServiceNode.run`); its figures: ``updates``, those done (skipped
        ones not counted).

        Raises:
            BadUpdatesError: ``learner.max_bad_updates`` updates in a row were skipped; the
                learner stopped without writing a checkpoint (the message names the last good
                one).
        """
        self._max_updates, self._done, self._failed = max_updates, 0, None
        # a learner.jsonl line with the first version, written before any actor can see it,
        # so that the next learner numbers above it even if this one dies before its first
        # window (services.learner.versions.first_version)
        start = LearnerRow(self.learner.updates, weights_version=self.weights.version)
        self.keeper.learner_row(start)
        return self.run()

    def declare(self, session: zenoh.Session, first: bool) -> list[object]:
        cfg = self.config
        replay = ReplayClient(
            session, self.keys, cfg.network.timeout_s, on_bad_reply=self.sampling.on_bad
        )
        # DROP: with BLOCK one cut-off host's full queue at the router holds back every other
        # host's messages; an actor that missed a publication asks weights/latest
        self._weights_pub = WeightsOut(session, self.keys)
        text = to_toml(cfg, comments=False)
        self._config_reply = encode(RunConfigText(text, hashlib.sha256(text.encode()).hexdigest()))
        prefetch = self.sampling.prefetcher(replay, cfg, lambda: self.weights.version)
        self._session_parts = (replay, prefetch)
        return [
            session.declare_queryable(self.keys.weights_latest, self.on_latest),
            session.declare_queryable(self.keys.config, self.on_config),
            session.declare_subscriber(self.keys.telemetry_episodes, self.on_episode),
            session.declare_subscriber(self.keys.stats, self.on_replay_stats),
        ]

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        assert self._weights_pub is not None and self._session_parts is not None
        replay, prefetch = self._session_parts
        self.weights.publish(self._weights_pub)
        log.info("learner of run %r at update %d", self.config.run.name, self.learner.updates)
        left = None if self._max_updates is None else self._max_updates - self._done
        reopen = False
        try:
            applied, reopen = self._train(prefetch, replay, self._weights_pub, left)
            self._done += applied
        except BadUpdatesError as exc:
            self._failed = exc
        except BaseException:
            prefetch.close()
            self.drain(session)  # a checkpoint, whatever ended the training
            raise
        prefetch.close()
        return Outcome.REOPEN if reopen else Outcome.DONE

    def drain(self, session: zenoh.Session) -> Outcome:
        self.keeper.drain_episodes(self.figures.started)
        if self._failed is None and self.save():
            log.info("stopped at update %d; checkpoint written", self.learner.updates)
        return Outcome.DONE

    def session_ended(self, session: zenoh.Session) -> None:
        self._weights_pub, self._session_parts = None, None

    def stopped(self) -> Served:
        self.keeper.record.close()
        if self._failed is not None:
            path = self.keeper.record.paths.checkpoint
            raise BadUpdatesError(stop_message(self._failed, path, path.exists())) from self._failed
        return Served(0, {"updates": self._done})

    def _train(
        self,
        prefetch: Prefetcher,
        replay: ReplayClient,
        weights_pub: WeightsOut,
        max_updates: int | None,
    ) -> tuple[int, bool]:
        """The training loop of :meth:`serve`; returns the updates applied, and whether the
        session is to be reopened: the replay has not answered through it (not even to say it
        holds samples back) for three ``network.timeout_s`` (:meth:`ReplayClient.silent_s`),
        which a session the router no longer routes to looks like."""
        lc, figures = self.config.learner, self.figures
        prioritized = self.config.replay.sampler == "prioritized"
        done = 0
        while not self.stop.is_set() and (max_updates is None or done < max_updates):
            if (silent := replay.silent_s()) is not None:
                log.warning(
                    "no answer from the replay for %.0f s through the open Zenoh session: "
                    "reopening it", silent,
                )  # fmt: skip
                return done, True
            self.keeper.drain_episodes(figures.started)
            self.keeper.retry(lambda: self.weights.reserve(self.weights.version + 1))
            if time.monotonic() - self._checkpointed_at >= lc.checkpoint_interval_s:
                self.save()
                self._checkpointed_at = time.monotonic()
            try:
                batch = prefetch.next(timeout_s=0.5)
            except queue.Empty:
                continue
            set_priorities = (
                functools.partial(replay.update_priorities, batch.ids.numpy())
                if prioritized else None
            )  # fmt: skip
            result = train_step(self.learner, batch, figures.window, set_priorities)
            if result is None:  # weights unchanged: no priorities, no publication
                continue
            figures.trained(result, batch.versions, self.weights.version)
            done += 1
            if self.learner.updates % lc.publish_every_updates == 0:
                self.weights.advance(weights_pub)
            if figures.window.due:
                row = figures.row(self.learner, self.weights.version, self.sampling.bad_samples)
                self.keeper.learner_row(row)
        return done, False


def main(config: Config, max_updates: int | None = None) -> int:
    """``tfd learner``: train until SIGTERM or Ctrl-C, then checkpoint; 1 (the reason logged)
    after ``learner.max_bad_updates`` skipped updates in a row."""
    try:
        refuse_second(config, "learner")  # before the networks are built: a run has one learner
    except SoleServiceError as exc:
        log.error("tfd learner: %s", exc)
        return 1
    node = LearnerNode(config, ServiceNode.stop_on_signals())  # before the precision timing
    node.handle_signals()
    try:
        node.serve(max_updates)
    except BadUpdatesError as exc:
        log.error("%s", exc)
        return 1
    return 0
