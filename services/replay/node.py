"""The replay service: the only replay module that touches Zenoh.

Handlers run on worker threads fed by Zenoh callbacks (which only enqueue). Inserts and samples
go through the rate limiter (:class:`RateLimiter`): an insert is stored and acknowledged only
while the actors are not ahead of the target samples-per-insert ratio, and a sample is answered
only once ``min_size_transitions`` are stored and while the learner is not ahead; the time each
side waits is a stat. Bad input gets an error reply and a counted rejection and never reaches the
store. So does a valid chunk the replay refuses: ``"incarnation"`` while another live process
holds its actor id (:mod:`services.replay.claims`, fed by a liveliness subscriber on
``alive/actor/*``), ``"stale"`` below its incarnation's duplicate window
(:mod:`services.replay.duplicates`).

Nothing a peer sends ends the process: every payload is decoded and checked before it reaches the
store, and a bad one gets an error reply and is counted per key (``rejected``) and by reason
(``refused_by_reason``). A valid chunk outside what the run allows is refused as ``"range"``: more
steps than ``actor.chunk_steps``, a robot beyond ``world.num_robots``, an actor id above
``replay.max_actor_id``, steps past ``world.max_steps``, or a frame that does not decode to the
run's ``image_px`` square (every frame is decompressed once, outside the lock: ``tfd bench replay``
reports ~6 us a top + first-person pair with zstd on these machines, ~0.2 ms for a chunk of 32
steps). Streams idle for ``replay.stream_idle_s`` are closed and their frames freed. Every queue a
peer can fill holds at most ``replay.queue_limit`` requests: beyond it an insert is answered
:class:`Throttled` (sent again), a sample request ``busy``, a priority update dropped (all counted).

Durability (:mod:`services.replay.durability`): an acknowledgement promises that the chunk is
kept. Every chunk is appended to the log, as the bytes that arrived, before it is stored, and
acknowledged only after that (and an fsync with ``replay.fsync = "always"``). A snapshot starts
every ``snapshot_interval_s``, once ``snapshot_log_bytes`` of log have piled up, and on SIGTERM:
the lock is held only to start a new log segment and copy the state; a snapshot thread writes
it while inserts and samples go on. A start restores the snapshot and replays the log after it.

A full disk (:mod:`common.diskspace`) is a state: an insert the log has no space for is answered
:class:`Throttled` with reason ``"disk"`` (nothing stored; the actor sends it again), a snapshot
that does not fit leaves no file behind and is tried again every
:data:`DISK_SNAPSHOT_RETRY_S`, and the status says ``disk_full`` until the writes succeed.
A second replay of a run refuses to start (:func:`~common.service.refuse_second`).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common.codec import CodecError, decompress_into
from common.config import Config
from common.diskspace import DiskState, free_bytes, is_disk_full
from common.run_record import RunPaths
from common.service import Outcome, Served, ServiceNode, SoleServiceError, refuse_second
from common.wire import (
    Ack,
    Chunk,
    ErrorReply,
    M,
    Priorities,
    ReplayStatus,
    SampleRequest,
    Throttled,
    WireError,
    decode,
    encode,
)
from services.replay.claims import ActorClaims
from services.replay.durability import Durability, store_chunk
from services.replay.flow import Freshness, Rate, RateLimiter, ReplayCounters
from services.replay.sampler import draw

log = logging.getLogger("tfd.replay")
POLL_S = 0.1
IDLE_CHECK_S = 1.0
# A sample request held back by the rate limiter or the minimum size is answered "timeout"
# (held back: ask again) after this share of its own timeout, so the asker hears the replay
# before it gives up on it. Held for the whole timeout, the answer came after the asker's
# Zenoh query had ended: during the warm-up to min_size_transitions (50,000 transitions,
# about two minutes with two actors on 2 cores) a learner heard nothing, took the replay for
# unreachable and reopened its session every 30 s.
SAMPLE_HOLD_FRACTION = 0.5
DISK_RETRY_MS = 1000  # a chunk the log had no space for is sent again after this
DISK_SNAPSHOT_RETRY_S = 5.0  # a snapshot a full disk refused is tried again after this


class ReplayNode(ServiceNode):
    """One replay service: store, sampler, limiter, and their Zenoh endpoints."""

    def __init__(self, config: Config, paths: RunPaths, start_empty: bool = False) -> None:
        super().__init__(config, "replay")
        cfg = config.replay
        self.paths = paths
        self.snapshot_path = paths.replay_snapshot
        self.rng = np.random.default_rng(config.learner.seed)
        lc = config.learner  # the default ratio is the local trainer's: Algorithm 1's
        spi = cfg.samples_per_insert or (
            lc.batch_size * lc.updates_per_env_step / config.world.num_robots
        )
        self.limiter = RateLimiter(spi, cfg.min_size_transitions, cfg.rate_error_buffer)
        self.counters = ReplayCounters()
        self.lock = threading.Condition()
        self.durability = Durability(config, paths)
        restored = self.durability.restore(start_empty)
        self.store, self.sampler = restored.store, restored.sampler
        self.counters.sampled = restored.sampled
        self._snapshot_lock = threading.Lock()  # one snapshot at a time
        self._snapshotter: threading.Thread | None = None
        self._last_snapshot = time.monotonic()
        self._ready: threading.Event | None = None  # serve()'s
        self._stats_pub: zenoh.Publisher | None = None  # of the session open now
        self._threads: list[threading.Thread] = []  # the workers
        limit = cfg.queue_limit
        self._inserts: queue.Queue[zenoh.Query] = queue.Queue(limit)
        self._samples: queue.Queue[tuple[float, zenoh.Query]] = queue.Queue(limit)
        self._status: queue.Queue[zenoh.Query] = queue.Queue(limit)
        self._priority_updates: queue.Queue[bytes] = queue.Queue(limit)
        self._frame = np.empty((config.world.image_px,) * 2, dtype=np.uint8)  # insert worker's
        self._stream_seen = dict.fromkeys(self.store.open_streams, time.monotonic())
        self._idle_checked = -math.inf
        self.claims = ActorClaims(live_s=2 * config.network.timeout_s)
        self._token_events: queue.SimpleQueue[tuple[int, bool]] = queue.SimpleQueue()
        self._rates = (time.monotonic(), self.store.inserted, 0)
        self._sample_rate = Rate()
        self.freshness = Freshness()
        self.disk = DiskState()  # what a full disk keeps from being written (diskspace)

    # ----------------------------------------------------------------- handlers
    def _reject(self, query: zenoh.Query, exc: WireError) -> None:
        with self.lock:
            self.counters.refused_by_reason[exc.reason] += 1
        self.rejected.count(str(query.key_expr), exc)
        query.reply_err(encode(ErrorReply(exc.reason, exc.detail)))

    def _decode(self, query: zenoh.Query, expected: type[M]) -> M | None:
        """The query's message, or ``None`` after an error reply and a counted rejection."""
        try:
            return decode(_payload(query), expected)
        except WireError as exc:
            self._reject(query, exc)
            return None

    def _check_range(self, chunk: Chunk) -> None:
        """Raise ``WireError("range")`` for a valid chunk this run cannot hold (see the module's
        docstring); decodes every frame, so call it outside the lock."""
        cfg = self.config
        limits = (
            (chunk.steps <= cfg.actor.chunk_steps, f"{chunk.steps} steps > actor.chunk_steps"),
            (chunk.robot < cfg.world.num_robots * cfg.actor.envs, f"robot {chunk.robot} of a "
             f"run of {cfg.world.num_robots} robots x {cfg.actor.envs} simulators per actor"),
            (chunk.actor <= cfg.replay.max_actor_id, f"actor id {chunk.actor} > "
             f"replay.max_actor_id {cfg.replay.max_actor_id}"),
            (chunk.first_step + chunk.steps <= cfg.world.max_steps, f"steps up to "
             f"{chunk.first_step + chunk.steps} > world.max_steps {cfg.world.max_steps}"),
        )  # fmt: skip
        for ok, why in limits:
            if not ok:
                raise WireError("range", f"chunk {chunk.seq} of actor {chunk.actor}: {why}")
        for k, blob in enumerate(chunk.top + chunk.fpv):
            try:
                decompress_into(blob, self._frame, cfg.replay.codec)
            except CodecError as exc:
                raise WireError("range", f"chunk {chunk.seq} frame {k}: {exc}") from exc

    def on_insert(self, query: zenoh.Query) -> None:
        with query:
            chunk = self._decode(query, Chunk)
            if chunk is None:
                return
            try:
                self._check_range(chunk)
            except WireError as exc:
                self._reject(query, exc)
                return
            with self.lock:
                refusal = self._refusal(chunk)
                if refusal is not None:
                    self._refuse(query, refusal)
                    return
                if not chunk.final:  # an actor's last chunks as it stops are always admitted
                    held = self._throttle(query, chunk)
                    if held:
                        return
                if self.stop.is_set():
                    return  # unacknowledged: the actor resends after a restart
                if not self._logged(query, chunk):
                    return
                ids = store_chunk(self.store, self.sampler, chunk)
                self._stream_seen[(chunk.actor, chunk.incarnation, chunk.robot)] = time.monotonic()
                if ids is None:
                    self.counters.duplicates += 1
                else:
                    self.freshness.arrived(chunk, time.monotonic())
                self.lock.notify_all()
            self.durability.commit()
            ack = Ack(chunk.actor, chunk.seq, len(ids or []), ids is None)
            query.reply(query.key_expr, encode(ack))

    def _logged(self, query: zenoh.Query, chunk: Chunk) -> bool:
        """Under the lock: append the chunk to the log; on a full disk answer
        :class:`Throttled` with reason ``"disk"`` (nothing stored: the actor sends it again)
        and return False. Another write error propagates (no ack)."""
        try:
            self.durability.append(_payload(query))
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            self.disk.say_failed(log, time.monotonic(), "log", self.paths.dir)
            query.reply_err(encode(Throttled(chunk.actor, chunk.seq, DISK_RETRY_MS, "disk")))
            return False
        self.disk.say_written(log, time.monotonic(), "log")
        return True

    def _refusal(self, chunk: Chunk) -> ErrorReply | None:
        """Under the lock, before the rate limiter and the log: why a valid chunk is refused
        (another live process holds its actor id, or it is below its incarnation's duplicate
        window), or ``None``. Liveliness changes queued since the last insert are applied first."""
        while True:
            try:
                self.claims.token(*self._token_events.get_nowait())
            except queue.Empty:
                break
        holder = self.claims.claim(chunk.actor, chunk.sender, time.monotonic())
        if holder is not None:
            return ErrorReply(
                "incarnation",
                f"actor id {chunk.actor} is held by another live process (incarnation "
                f"{holder:#x}); this sender is {chunk.sender:#x}",
            )
        if self.store.verdict(chunk) == "stale":
            return ErrorReply(
                "stale",
                f"chunk {chunk.seq} of actor {chunk.actor} incarnation {chunk.incarnation:#x} is "
                "below the duplicate filter's window: whether it is stored cannot be told",
            )
        return None

    def _refuse(self, query: zenoh.Query, refusal: ErrorReply) -> None:
        """Under the lock: count, log and answer a refused chunk (nothing of it is stored)."""
        self.counters.refused_by_reason[refusal.reason] += 1
        log.warning("refused a chunk (%s: %s)", refusal.reason, refusal.message)
        query.reply_err(encode(refusal))

    def on_token(self, sample: zenoh.Sample) -> None:
        """An actor's liveliness token (``alive/actor/<id>``) declared or released: queued for
        the insert worker (a Zenoh callback only enqueues)."""
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        if ident.isdigit() and int(ident) <= self.config.replay.max_actor_id:
            self._token_events.put((int(ident), sample.kind == zenoh.SampleKind.PUT))

    def _throttle(self, query: zenoh.Query, chunk: Chunk) -> bool:
        """Under the lock: wait up to ``replay.throttle_reply_s`` for the rate limiter; if it
        still holds inserts back, answer :class:`Throttled` (True) instead of keeping the actor
        waiting past its timeout."""
        deadline = time.monotonic() + self.config.replay.throttle_reply_s
        waited = self._wait(
            lambda: (
                time.monotonic() >= deadline
                or self.limiter.can_insert(
                    self.store.inserted, self.counters.sampled, self.store.size
                )
            )
        )
        self.counters.insert_blocked_s += waited
        if self.stop.is_set() or self.limiter.can_insert(
            self.store.inserted, self.counters.sampled, self.store.size
        ):
            return False
        self.counters.throttled += 1
        needed = self.limiter.samples_until_insert(self.store.inserted, self.counters.sampled)
        rate = self._sample_rate.per_s(time.monotonic(), self.counters.sampled)
        retry_s = min(max(needed / rate, 0.05), 1.0) if rate > 0 else 1.0
        query.reply_err(encode(Throttled(chunk.actor, chunk.seq, int(1000 * retry_s))))
        return True

    def on_sample(self, job: tuple[float, zenoh.Query]) -> None:
        arrived, query = job
        with query:
            request = self._decode(query, SampleRequest)
            if request is None:
                return
            # answered before the asker gives up, held back or not: a learner that hears
            # nothing for long (the warm-up to min_size_transitions) reopens its session
            deadline = arrived + SAMPLE_HOLD_FRACTION * request.timeout_ms / 1000
            with self.lock:
                self.freshness.learner_at(request.weights_version, arrived)
                waited = self._wait(
                    lambda: (
                        time.monotonic() >= deadline
                        or self.limiter.can_sample(
                            self.store.inserted,
                            self.counters.sampled,
                            self.store.size,
                            request.batch,
                        )
                    )
                )
                self.counters.sample_blocked_s += waited
                if self.stop.is_set():
                    return
                if time.monotonic() >= deadline:  # held back: "ask again", nothing sampled
                    query.reply_err(encode(ErrorReply("timeout", "no sample before the deadline")))
                    return
                learner = self.config.learner
                sample, _ = draw(
                    self.store, self.sampler, self.rng, request.batch, learner.n_step, learner.gamma
                )
                self.counters.sampled += request.batch
                self._sample_rate.per_s(time.monotonic(), self.counters.sampled)
                self.lock.notify_all()
            query.reply(query.key_expr, encode(sample))

    def on_priorities(self, payload: bytes) -> None:
        try:
            msg = decode(payload, Priorities)
        except WireError as exc:
            with self.lock:
                self.counters.refused_by_reason[exc.reason] += 1
            self.rejected.count(self.keys.priorities, exc)
            return
        with self.lock:
            known = [
                (self.store.position(int(i)), td)
                for i, td in zip(msg.ids, msg.priorities, strict=True)
            ]
            kept = [(pos, td) for pos, td in known if pos is not None]  # evicted ids: ignored
            if kept:
                positions = np.array([pos for pos, _ in kept], dtype=np.int64)
                self.sampler.update(positions, np.array([td for _, td in kept], dtype=np.float32))

    def _wait(self, ready: object) -> float:
        """Wait on the condition until ``ready()`` or stop; returns the seconds waited."""
        start = time.monotonic()
        while not ready() and not self.stop.is_set():  # type: ignore[operator]
            self.lock.wait(POLL_S)
        return time.monotonic() - start

    # ----------------------------------------------------------------- stats, snapshots
    def status(self) -> ReplayStatus:
        """The replay's figures; the rates are since the previous call."""
        with self.lock:
            now = time.monotonic()
            then, inserted, sampled = self._rates
            dt = max(now - then, 1e-9)
            store, c = self.store, self.counters
            self._rates = (now, store.inserted, c.sampled)
            return ReplayStatus(
                size=int(store.size), inserted=int(store.inserted), sampled=c.sampled,
                insert_per_s=(store.inserted - inserted) / dt,
                sample_per_s=(c.sampled - sampled) / dt,
                frame_bytes=int(store.frame_bytes), frames_held=int(store.frames_held),
                duplicates=c.duplicates, insert_blocked_s=c.insert_blocked_s,
                sample_blocked_s=c.sample_blocked_s, capacity=int(store.capacity),
                refused_by_reason=dict(c.refused_by_reason), rejected=self.rejected.counts(),
                insert_lag_versions_mean=self.freshness.figures.lag_versions_mean,
                insert_lag_versions_p95=self.freshness.figures.lag_versions_p95,
                insert_lag_s_mean=self.freshness.figures.lag_s_mean,
                insert_lag_s_p95=self.freshness.figures.lag_s_p95,
                disk_full=self.disk.full, free_bytes=free_bytes(self.paths.dir),
            )  # fmt: skip

    def write_snapshot(self) -> float:
        """Copy the state under the lock (the log moves on to a new segment there), write it
        outside the lock, then delete the log segments it holds; returns the seconds it took.

        Raises:
            OSError: the snapshot or the new segment cannot be written (the log is kept).
        """
        start = time.monotonic()
        with self._snapshot_lock:
            into = self.store.state_buffers()  # fresh memory touched outside the lock
            with self.lock:
                locked, c = time.monotonic(), self.counters
                frozen = self.durability.freeze(self.store, self.sampler, c.sampled, into)
                held = time.monotonic() - locked
            size = self.durability.write(frozen)
        seconds = time.monotonic() - start
        log.info(
            "snapshot of %d transitions, %.0f MB, in %.2f s (the lock held %.1f ms)",
            frozen.state.size, size / 1e6, seconds, 1000 * held,
        )  # fmt: skip
        return seconds

    def _snapshot_job(self) -> None:
        try:
            self.write_snapshot()
        except OSError as exc:  # e.g. a full disk: keep serving, try again later
            if is_disk_full(exc):
                self.disk.say_failed(log, time.monotonic(), "snapshot", self.paths.dir)
            else:
                log.error("snapshot failed: %s", exc)
        else:
            self.disk.say_written(log, time.monotonic(), "snapshot")

    def _close_idle_streams(self, now: float) -> None:
        """Close the streams without a chunk for ``replay.stream_idle_s`` (frames freed); looks
        at most once per :data:`IDLE_CHECK_S`, as it walks every stream under the lock."""
        idle_s = self.config.replay.stream_idle_s
        if now - self._idle_checked < min(IDLE_CHECK_S, idle_s / 2):
            return
        self._idle_checked = now
        with self.lock:
            idle = [k for k, seen in self._stream_seen.items() if now - seen > idle_s]
            for key in idle:
                self.store.close_stream(key)
                del self._stream_seen[key]
        if idle:
            log.info("closed %d streams idle for over %g s", len(idle), idle_s)

    def _housekeeping(self, now: float) -> None:
        """From the serve loop: start a snapshot when one is due; fsync the log when due; close
        idle streams."""
        cfg = self.config.replay
        self._close_idle_streams(now)
        piled = 0 < cfg.snapshot_log_bytes <= self.durability.log_bytes
        due = now - self._last_snapshot >= cfg.snapshot_interval_s or piled
        if self.disk.full and now - self._last_snapshot < DISK_SNAPSHOT_RETRY_S:
            due = False  # a full disk: a copy of the whole state at most this often
        if due and (self._snapshotter is None or not self._snapshotter.is_alive()):
            self._snapshotter = threading.Thread(target=self._snapshot_job, daemon=True)
            self._snapshotter.start()
            self._last_snapshot = now
        try:
            self.durability.sync_if_due(now)
        except OSError as exc:
            log.error("log fsync failed: %s", exc)

    def _finish(self) -> None:
        """At stop, once the workers are done: the last snapshot, or at least a synced log."""
        if self._snapshotter is not None:
            self._snapshotter.join()
        try:
            seconds = self.write_snapshot()
        except OSError as exc:
            log.error("stopped without a snapshot (%s); the log keeps what was stored", exc)
            self.durability.close(sync=True)
        else:
            log.info("stopped: snapshot of %d transitions in %.2f s", self.store.size, seconds)
            self.durability.close(sync=False)

    # ----------------------------------------------------------------- bounded queues
    def _full(self, key: object, what: str) -> None:
        self.rejected.count(str(key), f"{what} queue full ({self.config.replay.queue_limit})")

    def _enqueue_insert(self, query: zenoh.Query) -> None:
        """Zenoh's callback: queue an insert, or (queue full) answer Throttled: sent again."""
        try:
            self._inserts.put_nowait(query)
        except queue.Full:
            self._full(query.key_expr, "insert")
            with query:
                query.reply_err(encode(Throttled(0, 0, 1000, "queue")))

    def _enqueue_sample(self, query: zenoh.Query) -> None:
        try:
            self._samples.put_nowait((time.monotonic(), query))
        except queue.Full:
            self._full(query.key_expr, "sample")
            with query:
                query.reply_err(encode(ErrorReply("busy", "sample queue full: ask again")))

    def _enqueue_status(self, query: zenoh.Query) -> None:
        try:
            self._status.put_nowait(query)
        except queue.Full:
            self._full(query.key_expr, "status")
            with query:  # unanswered: finished at once, the asker does not wait its timeout
                pass

    def _enqueue_priorities(self, sample: zenoh.Sample) -> None:
        try:
            self._priority_updates.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            self._full(sample.key_expr, "priorities")

    # ----------------------------------------------------------------- the service
    def _worker(self, jobs: queue.Queue[Any], handle: object) -> None:
        while not self.stop.is_set():
            try:
                query = jobs.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                handle(query)  # type: ignore[operator]
            except Exception:  # a handler bug must not take the service down
                log.exception("handler failed")

    def _priority_worker(self) -> None:
        while not self.stop.is_set():
            try:
                self.on_priorities(self._priority_updates.get(timeout=POLL_S))
            except queue.Empty:
                continue

    def serve(self, ready: threading.Event | None = None) -> Served:
        """Run until :attr:`stop` is set (SIGTERM/SIGINT when run by :func:`main`), then write
        the last snapshot (:meth:`~common.service.ServiceNode.run`); ``ready`` is set once it
        serves. Its figures: the transitions stored and inserted."""
        self._ready = ready
        return self.run()

    def status_handler(self) -> Callable[[zenoh.Query], None]:
        return self._enqueue_status  # answered by a worker, with the store's lock

    def declare(self, session: zenoh.Session, first: bool) -> list[object]:
        self._stats_pub = session.declare_publisher(self.keys.stats)
        jobs = [(self._inserts, self.on_insert), (self._samples, self.on_sample)]
        jobs.append((self._status, self.reply_status))
        self._threads = [threading.Thread(target=self._worker, args=j, daemon=True) for j in jobs]
        self._threads.append(threading.Thread(target=self._priority_worker, daemon=True))
        for t in self._threads:
            t.start()
        return [
            session.declare_queryable(self.keys.insert, self._enqueue_insert),
            session.declare_queryable(self.keys.sample, self._enqueue_sample),
            session.declare_subscriber(self.keys.priorities, self._enqueue_priorities),
            session.liveliness().declare_subscriber(
                self.keys.alive("actor", "*"), self.on_token, history=True
            ),
        ]

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        assert self._stats_pub is not None
        log.info("replay of run %r serving (%d stored)", self.config.run.name, self.store.size)
        if self._ready is not None:
            self._ready.set()
        last_stats = self._last_snapshot = time.monotonic()
        while not self.stop.wait(POLL_S):
            now = time.monotonic()
            if now - last_stats >= self.config.replay.stats_interval_s:
                with self.lock:
                    self.freshness.window()
                self._stats_pub.put(encode(self.status()))
                last_stats = now
            self._housekeeping(now)
        return Outcome.DONE

    def drain(self, session: zenoh.Session) -> Outcome:
        with self.lock:
            self.lock.notify_all()
        for t in self._threads:
            t.join(timeout=5)
        self._finish()
        self._stats_pub = None  # closed with the session
        return Outcome.DONE

    def stopped(self) -> Served:
        return Served(0, {"stored": self.store.size, "inserted": self.store.inserted})


def _payload(query: zenoh.Query) -> bytes:
    return query.payload.to_bytes() if query.payload is not None else b""


def main(config: Config, start_empty: bool = False) -> int:
    """``tfd replay``: serve until SIGTERM or Ctrl-C, then snapshot and exit."""
    try:
        refuse_second(config, "replay")  # before the snapshot is read: a run has one replay
    except SoleServiceError as exc:
        log.error("tfd replay: %s", exc)
        return 1
    node = ReplayNode(config, RunPaths.of(config.run), start_empty)
    node.handle_signals()
    node.serve()
    return 0
