"""The replay service: the only replay module that touches Zenoh.

It wires Zenoh's endpoints onto the replay's parts. Zenoh callbacks only enqueue, each onto a
bounded queue of at most ``replay.queue_limit`` requests (:mod:`services.replay.workers`) that a
worker thread of its own hands to the node's ``on_<message>`` handler; beyond the limit an insert
is answered :class:`Throttled` (sent again), a sample request ``busy``, a status query left
unanswered and a priority update dropped (all counted). The handlers share the store, the
sampler, the rate limiter (:class:`~services.replay.flow.RateLimiter`) and the counters under
one lock (:mod:`services.replay.table`):

- ``insert`` (:mod:`services.replay.inserts`): a chunk is stored and acknowledged only while the
  actors are not ahead of the target samples-per-insert ratio. A valid chunk the replay refuses
  gets an error reply: ``"range"`` outside what the run allows (its frames decoded once, outside
  the lock: ``tfd bench replay`` reports ~6 us a top + first-person pair with zstd on these
  machines, ~0.2 ms for a chunk of 32 steps), ``"incarnation"`` while another live process holds
  its actor id (:mod:`services.replay.claims`, fed by a liveliness subscriber on
  ``alive/actor/*``), ``"stale"`` below its incarnation's duplicate window
  (:mod:`services.replay.duplicates`).
- ``sample`` (:mod:`services.replay.samples`): answered only once ``min_size_transitions`` are
  stored and while the learner is not ahead; the time each side waits is a stat.
- ``priorities``: the learner's TD errors into the sampler; ``status``: :class:`ReplayStatus`,
  also published on ``replay/stats`` every ``replay.stats_interval_s``.

Nothing a peer sends ends the process: every payload is decoded and checked before it reaches the
store, and a bad one gets an error reply and is counted per key (``rejected``) and by reason
(``refused_by_reason``). Streams idle for ``replay.stream_idle_s`` are closed and their frames
freed (:mod:`services.replay.streams`).

Durability (:mod:`services.replay.durability`): an acknowledgement promises that the chunk is
kept. Every chunk is appended to the log, as the bytes that arrived, before it is stored, and
acknowledged only after that (and an fsync with ``replay.fsync = "always"``). A snapshot
(:mod:`services.replay.snapshotter`) starts every ``snapshot_interval_s``, once
``snapshot_log_bytes`` of log have piled up, and on SIGTERM: the lock is held only to start a new
log segment and copy the state; a snapshot thread writes it while inserts and samples go on. A
start restores the snapshot and replays the log after it.

A full disk (:mod:`common.diskspace`) is a state: an insert the log has no space for is answered
:class:`Throttled` with reason ``"disk"`` (nothing stored; the actor sends it again), a snapshot
that does not fit leaves no file behind and is tried again every
:data:`~services.replay.snapshotter.DISK_SNAPSHOT_RETRY_S`, and the status says ``disk_full``
until the writes succeed. A second replay of a run refuses to start
(:func:`~common.service.refuse_second`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common.config import Config
from common.run_record import RunPaths
from common.service import Outcome, Served, ServiceNode, SoleServiceError, refuse_second
from common.wire import (
    Chunk,
    ErrorReply,
    M,
    Message,
    Priorities,
    ReplayStatus,
    SampleRequest,
    Throttled,
    WireError,
    decode,
    encode,
)
from services.replay.durability import Durability
from services.replay.inserts import InsertPath
from services.replay.samples import SamplePath
from services.replay.snapshotter import Snapshotter
from services.replay.table import POLL_S, ReplayTable
from services.replay.workers import Jobs

log = logging.getLogger("tfd.replay")
QUEUE_RETRY_MS = 1000  # an insert a full queue refused is sent again after this
JOIN_S = 5.0  # at the stop, how long each worker is waited for


class ReplayNode(ServiceNode):
    """One replay service: its parts (the module doc) and their Zenoh endpoints."""

    def __init__(self, config: Config, paths: RunPaths, start_empty: bool = False) -> None:
        super().__init__(config, "replay")
        self.paths = paths
        rng = np.random.default_rng(config.learner.seed)
        self.durability = Durability(config, paths)
        restored = self.durability.restore(start_empty)
        self.table = ReplayTable(config, restored, self.stop, paths.dir)
        self.inserts = InsertPath(config, self.table, self.durability)
        self.samples = SamplePath(config, self.table, rng)
        self.snapshots = Snapshotter(config.replay, self.table, self.durability)
        limit = config.replay.queue_limit
        self._insert_jobs: Jobs[zenoh.Query] = Jobs(limit, self.on_insert, self.stop)
        self._sample_jobs: Jobs[tuple[float, zenoh.Query]] = Jobs(limit, self.on_sample, self.stop)
        self._status_jobs: Jobs[zenoh.Query] = Jobs(limit, self.reply_status, self.stop)
        self._priority_jobs: Jobs[bytes] = Jobs(limit, self.on_priorities, self.stop)
        self._ready: threading.Event | None = None  # serve()'s
        self._stats_pub: zenoh.Publisher | None = None  # of the session open now

    # ----------------------------------------------------------------- handlers
    def _reject(self, query: zenoh.Query, exc: WireError) -> None:
        self.table.count_refused(exc.reason)
        self.rejected.count(str(query.key_expr), exc)
        query.reply_err(encode(ErrorReply(exc.reason, exc.detail)))

    def _decode(self, query: zenoh.Query, expected: type[M]) -> M | None:
        """The query's message, or ``None`` after an error reply and a counted rejection."""
        try:
            return decode(_payload(query), expected)
        except WireError as exc:
            self._reject(query, exc)
            return None

    def on_insert(self, query: zenoh.Query) -> None:
        """A chunk: answered by the insert path (an ack only once it is logged)."""
        with query:
            chunk = self._decode(query, Chunk)
            if chunk is None:
                return
            try:
                answer = self.inserts.insert(chunk, _payload(query))
            except WireError as exc:  # "range": a chunk this run cannot hold
                self._reject(query, exc)
                return
            _answer(query, answer)

    def on_token(self, sample: zenoh.Sample) -> None:
        """An actor's liveliness token (``alive/actor/<id>``) declared or released: queued for
        the insert worker (a Zenoh callback only enqueues)."""
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        if ident.isdigit() and int(ident) <= self.config.replay.max_actor_id:
            self.inserts.token(int(ident), sample.kind == zenoh.SampleKind.PUT)

    def on_sample(self, job: tuple[float, zenoh.Query]) -> None:
        """A sample request, with the time it arrived: answered by the sample path."""
        arrived, query = job
        with query:
            request = self._decode(query, SampleRequest)
            if request is not None:
                _answer(query, self.samples.sample(request, arrived))

    def on_priorities(self, payload: bytes) -> None:
        try:
            msg = decode(payload, Priorities)
        except WireError as exc:
            self.table.count_refused(exc.reason)
            self.rejected.count(self.keys.priorities, exc)
            return
        self.samples.update_priorities(msg)

    def status(self) -> ReplayStatus:
        """The replay's figures; the rates are since the previous call."""
        return self.table.status(self.rejected.counts())

    # ----------------------------------------------------------------- bounded queues
    def _full(self, key: object, what: str) -> None:
        self.rejected.count(str(key), f"{what} queue full ({self.config.replay.queue_limit})")

    def _enqueue_insert(self, query: zenoh.Query) -> None:
        """Zenoh's callback: queue an insert, or (queue full) answer Throttled: sent again."""
        if not self._insert_jobs.offer(query):
            self._full(query.key_expr, "insert")
            with query:
                query.reply_err(encode(Throttled(0, 0, QUEUE_RETRY_MS, "queue")))

    def _enqueue_sample(self, query: zenoh.Query) -> None:
        if not self._sample_jobs.offer((time.monotonic(), query)):
            self._full(query.key_expr, "sample")
            with query:
                query.reply_err(encode(ErrorReply("busy", "sample queue full: ask again")))

    def _enqueue_status(self, query: zenoh.Query) -> None:
        if not self._status_jobs.offer(query):
            self._full(query.key_expr, "status")
            with query:  # unanswered: finished at once, the asker does not wait its timeout
                pass

    def _enqueue_priorities(self, sample: zenoh.Sample) -> None:
        if not self._priority_jobs.offer(sample.payload.to_bytes()):
            self._full(sample.key_expr, "priorities")

    # ----------------------------------------------------------------- the service
    def _jobs(self) -> list[Jobs[Any]]:
        return [self._insert_jobs, self._sample_jobs, self._status_jobs, self._priority_jobs]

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
        for jobs in self._jobs():
            jobs.start()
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
        log.info(
            "replay of run %r serving (%d stored)", self.config.run.name, self.table.store.size
        )
        if self._ready is not None:
            self._ready.set()
        last_stats = time.monotonic()
        self.snapshots.serving(last_stats)
        while not self.stop.wait(POLL_S):
            now = time.monotonic()
            if now - last_stats >= self.config.replay.stats_interval_s:
                self.table.next_window()
                self._stats_pub.put(encode(self.status()))
                last_stats = now
            self.table.close_idle_streams(now)
            self.snapshots.tick(now)
        return Outcome.DONE

    def drain(self, session: zenoh.Session) -> Outcome:
        with self.table.lock:
            self.table.lock.notify_all()
        for jobs in self._jobs():
            jobs.join(JOIN_S)
        self.snapshots.finish()
        self._stats_pub = None  # closed with the session
        return Outcome.DONE

    def stopped(self) -> Served:
        store = self.table.store
        return Served(0, {"stored": store.size, "inserted": store.inserted})


def _payload(query: zenoh.Query) -> bytes:
    return query.payload.to_bytes() if query.payload is not None else b""


def _answer(query: zenoh.Query, answer: Message | None) -> None:
    """Reply ``answer`` on the query's key: an :class:`ErrorReply` or a :class:`Throttled` as an
    error reply, anything else as a reply; ``None``: no answer (the query ends unanswered)."""
    if isinstance(answer, ErrorReply | Throttled):
        query.reply_err(encode(answer))
    elif answer is not None:
        query.reply(query.key_expr, encode(answer))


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
