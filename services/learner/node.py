"""The learner service: the only learner module that touches Zenoh.

Batches come from the replay through a :class:`~common.bus.Prefetcher` (queries in flight,
decompression on its threads); each update's TD errors go back as priorities when the replay is
prioritised; weights are published every ``publish_every_updates`` (safetensors bytes with a
version; float32 on ``weights``, bfloat16 on ``weights/bf16`` for actors acting in bf16, each while
subscribed, :class:`~common.bus.WeightsOut`) and answered in float32 on ``weights/latest`` for late
joiners; the target syncs every ``target_sync_updates``; a checkpoint is written every
``checkpoint_interval_s`` and on SIGTERM and resumed at start (the newest that verifies, else the
one before). Versions never go back across restarts (:func:`first_version`) and every message
carries this process's ``incarnation``; a version is made durable (:mod:`services.learner.versions`)
before it is published, so a restart starts above every version ever published. ``learner.jsonl``
(with the replay's size and env steps from its published stats) and ``episodes.jsonl`` (from the
actors' episode telemetry) are written to the run record, and into its TensorBoard event file
(:mod:`common.run_record`). The time of every publication is kept, so the policy lag of the trained
rows (:mod:`common.policy_lag`) is measured in versions and seconds; each window's figures go into
``learner.jsonl`` and the latest measured into the status.

Nothing a peer sends ends the learner: an episode message that fails validation is refused
(:meth:`~common.service.ServiceNode.decode`, ``rejected`` in the status), and one that finds
the bounded episode queue (:data:`EPISODE_QUEUE`) full is dropped and counted there too; a
sample reply that fails to decode or holds a frame that does not decompress is skipped
(``bad_samples``); an update with a non-finite loss or gradient is skipped (``skipped_updates``,
neither published nor checkpointed) and ``learner.max_bad_updates`` of them in a row stop the
learner without a checkpoint, so the last good one stays (:mod:`services.learner.update`).

Nor does a full disk (:mod:`common.diskspace`): a checkpoint, a record row or the weights
ceiling that cannot be written is named in the status (``disk_full``) and the log, training goes
on, and the write is tried again (the next checkpoint, row or publication). A version whose
ceiling cannot be written is not published: the actors keep the weights they hold.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
import queue
import threading
import time

import torch
import zenoh

from common.bus import Prefetcher, ReplayClient, WeightsOut
from common.config import Config, to_toml
from common.diskspace import DiskState, free_bytes, is_disk_full
from common.model import weights_to_bytes
from common.policy_lag import LagFigures, PolicyLag
from common.run_record import EpisodeRow, LearnerRow, RunRecord, new_incarnation
from common.service import (
    Outcome,
    Rejections,
    Served,
    ServiceNode,
    SoleServiceError,
    refuse_second,
)
from common.wire import (
    LATEST_DTYPE,
    EpisodeEnd,
    LearnerStatus,
    ReplayStatus,
    RunConfigText,
    Sample,
    Weights,
    encode,
)
from services.learner import checkpoint
from services.learner.checkpoint import CheckpointError
from services.learner.update import (
    LOG_EVERY,
    BadUpdatesError,
    Learner,
    LossWindow,
    stop_message,
    train_step,
)
from services.learner.versions import CeilingError, VersionCeiling, read_ceiling, write_ceiling

log = logging.getLogger("tfd.learner")
EPISODE_QUEUE = 10_000  # episode messages waiting to be written; more are dropped (counted)
DISK_RETRY_S = 1.0  # a full disk: how often the held-back writes are tried again
MAX_SHOWN = 40  # characters of a refused weights/latest parameter that its count shows


def first_version(saved: int | None, logged: int | None, publish_every_updates: int) -> int:
    """The weights version a learner starts at: 0 in a new run; after a restart, one above
    every version the learners before it can have published, so versions never go back and
    the actors take the new weights at once.

    ``saved`` is the checkpoint's version, ``logged`` that of the last line of
    ``learner.jsonl``. A learner writes a line as it starts and one every ``LOG_EVERY``
    updates, and publishes once every ``publish_every_updates``, so past its last line it can
    have published at most ``ceil(LOG_EVERY / publish_every_updates)`` more versions before it
    was killed: the start is ``max(saved, logged)`` plus that plus one. Lines are flushed at
    once and the checkpoint is fsynced, so a SIGKILL loses neither; the checkpoint alone would
    not do, being up to ``checkpoint_interval_s`` old. Asking the live actors which version
    they hold would miss the actors that have gone, whose rows are still in the replay and
    measured for the policy lag; the record covers them too. Should the lines be lost as well
    (a power cut), the actors still take a lower version, since it comes from a learner
    incarnation they have never seen (:class:`~common.wire.Weights`).
    """
    known = [v for v in (saved, logged) if v is not None]
    if not known:
        return 0
    return max(known) + math.ceil(LOG_EVERY / publish_every_updates) + 1


class LearnerNode(ServiceNode):
    """One learner: networks, optimiser, prefetcher, publications, checkpoints."""

    def __init__(self, config: Config, stop: threading.Event | None = None) -> None:
        super().__init__(config, "learner", stop=stop)
        self.learner = Learner(config.learner, seed=config.learner.seed)
        self.incarnation = new_incarnation()
        self.record = RunRecord(config, fresh=False, incarnation=self.incarnation)
        self.episodes = 0
        self.recent = (0.0, 0.0)  # loss and mean Q of the last update, for the viewer
        # the replay's size and env steps (inserted / robots) as last published; None: not yet
        self.replay_figures: tuple[int | None, int | None] = (None, None)
        self.lag = PolicyLag()
        self.lag_figures = LagFigures(rows=0, timed=0)  # the latest window that measured any
        self.disk = DiskState()
        self.ceiling = VersionCeiling(None)
        self.version = self._resume()
        self.latest = self._weights()
        self.latest_bf16: bytes | None = None  # the same in bfloat16, once a publication made it
        self._max_updates: int | None = None  # serve()'s
        self._done = 0  # updates serve() applied
        self._failed: BadUpdatesError | None = None
        self._weights_pub: WeightsOut | None = None  # of the session open now
        self._session_parts: tuple[ReplayClient, Prefetcher] | None = None
        self._episode_queue: queue.Queue[EpisodeEnd] = queue.Queue(maxsize=EPISODE_QUEUE)
        self._bad_samples = Rejections(log, self.keys.prefix)  # skipped sample replies, by key
        self._started = time.monotonic()
        self._start_updates = self.learner.updates
        self.window = LossWindow()  # since the last learner.jsonl row, across reopens
        self._disk_retried = -math.inf

    def _resume(self) -> int:
        """Restore the newest checkpoint that verifies and count episodes on from the record;
        returns the first weights version (:func:`first_version`)."""
        paths, every = self.record.paths, self.config.learner.publish_every_updates
        resumed = checkpoint.resume([paths.checkpoint, paths.checkpoint_prev], self.learner)
        saved: int | None = None
        if resumed is not None:
            for reason in resumed.skipped:
                log.warning("checkpoint not used: %s", reason)
            self.episodes = int(resumed.counters.get("episodes", 0))
            saved = int(resumed.counters.get("weights_version", self.learner.updates // every))
        self.episodes = max(self.episodes, self.record.last_episode)
        logged = (self.record.last_learner or {}).get("weights_version")
        logged = logged if isinstance(logged, int) else None
        try:
            self.ceiling = VersionCeiling(read_ceiling(paths.weights_version))
        except CeilingError as exc:
            log.warning("%s: numbering from the checkpoint and the record instead", exc)
        version = self.ceiling.first(saved, logged)
        if version is None:  # a run from before the ceiling, or a new one
            version = first_version(saved, logged, every)
        if not self.record.config_written:
            self._disk_failed("config")
        source = f"resumed {resumed.path}" if resumed is not None else "no checkpoint to resume"
        log.info(
            "%s: update %d, episode %d, weights version %d",
            source, self.learner.updates, self.episodes, version,
        )  # fmt: skip
        return version

    def _weights(self, dtype: torch.dtype = torch.float32) -> bytes:
        lc = self.config.learner
        msg = Weights(
            self.version, self.learner.updates, lc.variant,
            weights_to_bytes(self.learner.online, dtype), self.incarnation,
        )  # fmt: skip
        return encode(msg)

    def save(self) -> bool:
        """Write a checkpoint; False (logged) when the weights are not finite and none was
        written (:func:`checkpoint.save`)."""
        counters = {
            "episodes": self.episodes, "weights_version": self.version,
            "incarnation": self.incarnation,
        }  # fmt: skip
        try:
            checkpoint.save_run(self.record.paths, self.learner, counters, self.config)
        except CheckpointError as exc:
            log.error("%s", exc)
            return False
        except OSError as exc:
            if is_disk_full(exc):
                self._disk_failed("checkpoint")
            else:
                log.error("checkpoint not written (%s); trying again at the next", exc)
            return False
        self._disk_written("checkpoint")
        return True

    def _disk_failed(self, what: str) -> None:
        self.disk.say_failed(log, time.monotonic(), what, self.record.dir)

    def _disk_written(self, what: str) -> None:
        self.disk.say_written(log, time.monotonic(), what)

    def _recorded(self, written: bool) -> None:
        """A record row was written, or (False) a full disk refused it."""
        if written:
            self._disk_written("record")
        else:
            self._disk_failed("record")

    def _retry_writes(self) -> None:
        """On a full disk, at most once a :data:`DISK_RETRY_S`: write the record rows held
        back and the weights ceiling for the next publication, so the status clears once
        space is back (a checkpoint is tried again at its interval)."""
        full, now = self.disk.full, time.monotonic()
        if not full or now - self._disk_retried < DISK_RETRY_S:
            return
        self._disk_retried = now
        if "record" in full:
            self._recorded(self.record.flush())
        if "weights version" in full:
            self.reserve(self.version + 1)

    def reserve(self, version: int) -> bool:
        """Make ``version`` durable before it is published (:mod:`services.learner.versions`);
        False (said in the status and the log) when the ceiling cannot be written."""
        ceiling = self.ceiling.to_write(version)
        if ceiling is None:
            return True
        try:
            write_ceiling(self.record.paths.weights_version, ceiling)
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            self._disk_failed("weights version")
            return False
        self.ceiling.written(ceiling)
        self._disk_written("weights version")
        return True

    @property
    def bad_samples(self) -> int:
        """Sample replies skipped since this process started."""
        return sum(self._bad_samples.counts().values())

    def _on_bad_sample(self, key: str, exc: Exception) -> None:
        """A sample reply skipped (on the prefetch or a Zenoh thread): counted, logged
        rate-limited."""
        self._bad_samples.count(key, exc)

    def status(self) -> LearnerStatus:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        return LearnerStatus(
            updates=self.learner.updates, weights_version=self.version,
            updates_per_s=(self.learner.updates - self._start_updates) / elapsed,
            episodes=self.episodes, loss=self.recent[0], mean_q=self.recent[1],
            lag_versions_mean=self.lag_figures.lag_versions_mean,
            lag_versions_p95=self.lag_figures.lag_versions_p95,
            lag_s_mean=self.lag_figures.lag_s_mean, lag_s_p95=self.lag_figures.lag_s_p95,
            skipped_updates=self.learner.skipped_updates, bad_samples=self.bad_samples,
            rejected=self.rejected.counts(), precision=self.learner.precision.describe(),
            sessions_reopened=self.sessions_reopened, disk_full=self.disk.full,
            free_bytes=free_bytes(self.record.dir),
        )  # fmt: skip

    def _publish(self, pub: WeightsOut) -> None:
        """Put the latest weights, in float32 and, for actors acting in bf16, in bfloat16,
        remembering when (for the lag in seconds); not while the version is not durable."""
        if not self.reserve(self.version):
            return
        pub.put(self.latest, self.make_bf16)
        self.lag.published(self.version, time.monotonic())

    def make_bf16(self) -> bytes:
        """The latest weights in bfloat16, made once per version (by the training loop, never
        by a Zenoh thread: the network may be mid-update there) and kept for weights/latest."""
        if self.latest_bf16 is None:
            self.latest_bf16 = self._weights(torch.bfloat16)
        return self.latest_bf16

    def _record_start(self) -> None:
        """A ``learner.jsonl`` line with the first version, written before any actor can see
        it, so that the next learner numbers above it even if this one dies before its first
        window (:func:`first_version`)."""
        self._recorded(
            self.record.learner(LearnerRow(self.learner.updates, weights_version=self.version))
        )

    def on_latest(self, query: zenoh.Query) -> None:
        """``weights/latest``: the newest weights, in bfloat16 for an ask with ``dtype=bf16``
        once a publication made them (else float32, which a bf16 actor takes too). Another
        dtype is refused, counted, unanswered."""
        with query:
            dtype = query.parameters.get(LATEST_DTYPE)
            if dtype not in (None, "bf16", "float32"):
                why = f"{LATEST_DTYPE}={dtype[:MAX_SHOWN]!r}: not bf16 or float32"
                self.rejected.count(self.keys.weights_latest, why)
                return
            if not self.ceiling.covers(self.version):
                return  # not durable yet (a full disk): published once it is
            bf16 = self.latest_bf16 if dtype == "bf16" else None  # read once: a Zenoh thread
            query.reply(self.keys.weights_latest, bf16 if bf16 is not None else self.latest)

    def on_config(self, query: zenoh.Query) -> None:
        """The run's resolved configuration, for a host that joins (``tfd join``)."""
        with query:
            query.reply(self.keys.config, self._config_reply)

    def on_episode(self, sample: zenoh.Sample) -> None:
        """An actor's finished episode (on Zenoh's thread): checked, then queued for the
        training loop to write; refused when invalid or when the queue is full."""
        key = str(sample.key_expr)
        ep = self.decode(key, sample.payload.to_bytes(), EpisodeEnd)
        if ep is None:
            return
        try:
            self._episode_queue.put_nowait(ep)
        except queue.Full:
            self.rejected.count(key, "episode queue full")

    def _drain_episodes(self) -> None:
        while True:
            try:
                ep = self._episode_queue.get_nowait()
            except queue.Empty:
                return
            self.episodes += 1
            elapsed = time.monotonic() - self._started
            self._recorded(self.record.episode(EpisodeRow(self.episodes, ep, elapsed)))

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
        self._record_start()
        return self.run()

    def declare(self, session: zenoh.Session, first: bool) -> list[object]:
        cfg, lc = self.config, self.config.learner
        replay = ReplayClient(
            session, self.keys, cfg.network.timeout_s, on_bad_reply=self._on_bad_sample
        )
        # DROP: with BLOCK one cut-off host's full queue at the router holds back every other
        # host's messages; an actor that missed a publication asks weights/latest
        self._weights_pub = WeightsOut(session, self.keys)
        text = to_toml(cfg, comments=False)
        self._config_reply = encode(RunConfigText(text, hashlib.sha256(text.encode()).hexdigest()))
        self._session_parts = (replay, Prefetcher(
            functools.partial(self._sample, replay),
            lc.batch_size, lc.gamma, cfg.world.image_px, cfg.replay.codec,
            lc.prefetch_depth, lc.batches_per_request,
            on_bad=lambda exc: self._on_bad_sample(self.keys.sample, exc),
            nice=lc.prefetch_nice,
        ))  # fmt: skip
        return [
            session.declare_queryable(self.keys.weights_latest, self.on_latest),
            session.declare_queryable(self.keys.config, self.on_config),
            session.declare_subscriber(self.keys.telemetry_episodes, self.on_episode),
            session.declare_subscriber(self.keys.stats, self._on_replay_stats),
        ]

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        assert self._weights_pub is not None and self._session_parts is not None
        replay, prefetch = self._session_parts
        self._publish(self._weights_pub)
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
        self._drain_episodes()
        if self._failed is None and self.save():
            log.info("stopped at update %d; checkpoint written", self.learner.updates)
        return Outcome.DONE

    def session_ended(self, session: zenoh.Session) -> None:
        self._weights_pub, self._session_parts = None, None

    def stopped(self) -> Served:
        self.record.close()
        if self._failed is not None:
            path = self.record.paths.checkpoint
            raise BadUpdatesError(stop_message(self._failed, path, path.exists())) from self._failed
        return Served(0, {"updates": self._done})

    def _sample(self, replay: ReplayClient, rows: int) -> Sample:
        return replay.sample(rows, weights_version=self.version)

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
        which a session the router no longer routes to looks like (see
        :meth:`services.actor.node.ActorNode.serve`)."""
        lc = self.config.learner
        prioritized = self.config.replay.sampler == "prioritized"
        last_checkpoint = time.monotonic()
        done = 0
        while not self.stop.is_set() and (max_updates is None or done < max_updates):
            if (silent := replay.silent_s()) is not None:
                log.warning(
                    "no answer from the replay for %.0f s through this session: reopening it",
                    silent,
                )
                return done, True
            self._drain_episodes()
            self._retry_writes()
            if time.monotonic() - last_checkpoint >= lc.checkpoint_interval_s:
                self.save()
                last_checkpoint = time.monotonic()
            try:
                batch = prefetch.next(timeout_s=0.5)
            except queue.Empty:
                continue
            set_priorities = (
                functools.partial(replay.update_priorities, batch.ids.numpy())
                if prioritized else None
            )  # fmt: skip
            result = train_step(self.learner, batch, self.window, set_priorities)
            if result is None:  # weights unchanged: no priorities, no publication
                continue
            self.lag.observe(batch.versions, self.version, time.monotonic())
            self.recent = (result.loss, result.mean_q)
            done += 1
            if self.learner.updates % lc.publish_every_updates == 0 and self.reserve(
                self.version + 1
            ):
                self.version += 1
                self.latest, self.latest_bf16 = self._weights(), None
                self._publish(weights_pub)
            if self.window.due:
                self._record_losses()
        return done, False

    def _on_replay_stats(self, sample: zenoh.Sample) -> None:
        """The replay's published figures (on Zenoh's thread): its size and env steps for the
        record; a message that fails validation is refused and counted."""
        msg = self.decode(str(sample.key_expr), sample.payload.to_bytes(), ReplayStatus)
        if msg is not None:
            self.replay_figures = (msg.size, msg.inserted // self.config.world.num_robots)

    def _record_losses(self) -> None:
        """A line of ``learner.jsonl``: the mean loss and mean Q, the policy lag of the updates
        since the last one, and the replay's size and env steps as last published."""
        figures = self.lag.window()
        if figures.rows:
            self.lag_figures = figures
        lag = figures.known()
        size, steps = self.replay_figures
        loss, mean_q = self.window.take()
        row = LearnerRow(
            update=self.learner.updates, loss=loss, mean_q=mean_q, replay_size=size,
            global_step=steps,
            updates_per_s=round(self.status().updates_per_s, 3), weights_version=self.version,
            lag_versions_mean=lag.get("lag_versions_mean"),
            lag_versions_p50=lag.get("lag_versions_p50"),
            lag_versions_p95=lag.get("lag_versions_p95"), lag_s_mean=lag.get("lag_s_mean"),
            lag_s_p50=lag.get("lag_s_p50"), lag_s_p95=lag.get("lag_s_p95"),
            skipped_updates=self.learner.skipped_updates, bad_samples=self.bad_samples,
        )  # fmt: skip
        self._recorded(self.record.learner(row))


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
