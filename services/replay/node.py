"""The replay service: the only replay module that touches Zenoh.

Handlers run on worker threads fed by Zenoh callbacks (which only enqueue). Inserts and samples
go through the rate limiter (:class:`RateLimiter`): an insert is stored and acknowledged only
while the actors are not ahead of the target samples-per-insert ratio, and a sample is answered
only once ``min_size_transitions`` are stored and while the learner is not ahead; the time each
side waits is a stat. Bad input gets an error reply and a counted rejection and never reaches the
store. A snapshot is written every ``snapshot_interval_s`` and on SIGTERM, and restored at start.
"""

from __future__ import annotations

import collections
import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import zenoh

from common.batch import Sample
from common.bus import session_config
from common.config import Config
from common.wire import (
    Ack,
    Chunk,
    ErrorReply,
    Keys,
    Priorities,
    SampleRequest,
    Stats,
    WireError,
    decode,
    encode,
)
from services.replay import snapshot
from services.replay.sampler import PrioritizedSampler, UniformSampler
from services.replay.storage import FrameStore

log = logging.getLogger("tfd.replay")
POLL_S = 0.1


@dataclass
class RateLimiter:
    """Reverb-style: keep ``sampled`` within ``buffer`` of ``spi * (inserted - min_size)``."""

    samples_per_insert: float  # <= 0: no ratio, only the minimum size
    min_size: int
    buffer: float

    def _excess(self, inserted: int, sampled: int) -> float:
        return self.samples_per_insert * max(inserted - self.min_size, 0) - sampled

    def can_insert(self, inserted: int, sampled: int, size: int) -> bool:
        if self.samples_per_insert <= 0 or size < self.min_size:
            return True
        return self._excess(inserted, sampled) <= self.buffer

    def can_sample(self, inserted: int, sampled: int, size: int, batch: int) -> bool:
        if size < self.min_size:
            return False
        if self.samples_per_insert <= 0:
            return True
        return self._excess(inserted, sampled) - batch >= -self.buffer


@dataclass
class Counters:
    sampled: int = 0
    duplicates: int = 0
    insert_blocked_s: float = 0.0
    sample_blocked_s: float = 0.0
    rejections: collections.Counter[str] = field(default_factory=collections.Counter)


class ReplayNode:
    """One replay service: store, sampler, limiter, and their Zenoh endpoints."""

    def __init__(self, config: Config, snapshot_path: Path, start_empty: bool = False) -> None:
        self.config = config
        cfg = config.replay
        self.keys = Keys(config.run.name)
        self.snapshot_path = snapshot_path
        self.rng = np.random.default_rng(config.learner.seed)
        spi = cfg.samples_per_insert or config.learner.batch_size / config.world.num_robots
        self.limiter = RateLimiter(spi, cfg.min_size_transitions, cfg.rate_error_buffer)
        self.counters = Counters()
        self.lock = threading.Condition()
        self.stop = threading.Event()
        self.store, self.sampler = self._restore(start_empty)
        self._inserts: queue.Queue[zenoh.Query] = queue.Queue()
        self._samples: queue.Queue[tuple[float, zenoh.Query]] = queue.Queue()
        self._status: queue.Queue[zenoh.Query] = queue.Queue()
        self._priority_updates: queue.Queue[bytes] = queue.Queue()
        self._logged: set[str] = set()
        self._rates = (time.monotonic(), self.store.inserted, 0)

    def _new_sampler(self) -> UniformSampler | PrioritizedSampler:
        cfg = self.config.replay
        if cfg.sampler == "prioritized":
            return PrioritizedSampler(
                cfg.capacity_transitions, cfg.priority_alpha, cfg.priority_beta, cfg.priority_eps
            )
        return UniformSampler()

    def _restore(self, start_empty: bool) -> tuple[FrameStore, UniformSampler | PrioritizedSampler]:
        cfg = self.config.replay
        sampler = self._new_sampler()
        if self.snapshot_path.exists():
            try:
                store, extra = snapshot.read(
                    self.snapshot_path, cfg.capacity_transitions, self.config.world.frame_stack
                )
            except snapshot.SnapshotError:
                if not start_empty:
                    raise
                log.warning(
                    "snapshot %s unusable; starting empty as asked (file kept)", self.snapshot_path
                )
            else:
                if isinstance(sampler, PrioritizedSampler):
                    if "tree" in extra and len(extra["tree"]) == len(sampler.tree.tree):
                        sampler.tree.tree[:] = extra["tree"]
                        sampler.max_priority = float(extra["max_priority"][0])
                    else:  # saved by a uniform replay: every stored transition equally likely
                        for pos in range(store.size):
                            sampler.insert(pos)
                if "sampled" in extra:  # the rate limiter continues where it stopped
                    self.counters.sampled = int(extra["sampled"][0])
                log.info("restored %d transitions from %s", store.size, self.snapshot_path)
                return store, sampler
        return FrameStore(cfg.capacity_transitions, self.config.world.frame_stack), sampler

    # ----------------------------------------------------------------- handlers
    def _reject(self, query: zenoh.Query, exc: WireError) -> None:
        with self.lock:
            self.counters.rejections[exc.reason] += 1
        if exc.reason not in self._logged:
            self._logged.add(exc.reason)
            log.warning("rejected a message (%s); further ones are only counted", exc)
        query.reply_err(encode(ErrorReply(exc.reason, exc.detail)))

    def _payload(self, query: zenoh.Query) -> bytes:
        return query.payload.to_bytes() if query.payload is not None else b""

    def on_insert(self, query: zenoh.Query) -> None:
        with query:
            try:
                chunk = decode(self._payload(query), Chunk)
            except WireError as exc:
                self._reject(query, exc)
                return
            with self.lock:
                waited = self._wait(
                    lambda: self.limiter.can_insert(
                        self.store.inserted, self.counters.sampled, self.store.size
                    )
                )
                self.counters.insert_blocked_s += waited
                if self.stop.is_set():
                    return  # unacknowledged: the actor resends after a restart
                ids = self.store.insert_chunk(chunk)
                if ids is None:
                    self.counters.duplicates += 1
                else:
                    for tid in ids:
                        self.sampler.insert(tid % self.store.capacity)
                self.lock.notify_all()
            ack = Ack(chunk.actor, chunk.seq, len(ids or []), ids is None)
            query.reply(query.key_expr, encode(ack))

    def on_sample(self, job: tuple[float, zenoh.Query]) -> None:
        arrived, query = job
        with query:
            try:
                request = decode(self._payload(query), SampleRequest)
            except WireError as exc:
                self._reject(query, exc)
                return
            deadline = arrived + request.timeout_ms / 1000
            with self.lock:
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
                if time.monotonic() >= deadline:  # the asker has given up: sample nothing
                    query.reply_err(encode(ErrorReply("timeout", "no sample before the deadline")))
                    return
                positions, weights = self.sampler.sample(self.rng, request.batch, self.store.size)
                n, gamma = self.config.learner.n_step, self.config.learner.gamma
                sample = (
                    self.store.gather(positions)
                    if n == 1
                    else self.store.gather_n_step(positions, n, gamma)
                )
                self.counters.sampled += request.batch
                self.lock.notify_all()
            reply = Sample(**{**sample.__dict__, "weights": weights})
            query.reply(query.key_expr, encode(reply))

    def on_priorities(self, payload: bytes) -> None:
        try:
            msg = decode(payload, Priorities)
        except WireError as exc:
            with self.lock:
                self.counters.rejections[exc.reason] += 1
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
    def stats(self) -> Stats:
        with self.lock:
            now = time.monotonic()
            then, inserted, sampled = self._rates
            dt = max(now - then, 1e-9)
            store, c = self.store, self.counters
            values = {
                "size": store.size, "inserted": store.inserted, "sampled": c.sampled,
                "insert_per_s": (store.inserted - inserted) / dt,
                "sample_per_s": (c.sampled - sampled) / dt,
                "frame_bytes": store.frame_bytes, "frames_held": store.frames_held,
                "duplicates": c.duplicates, "insert_blocked_s": c.insert_blocked_s,
                "sample_blocked_s": c.sample_blocked_s, "capacity": store.capacity,
            }  # fmt: skip
            self._rates = (now, store.inserted, c.sampled)
            counts = {f"rejected_{k}": v for k, v in c.rejections.items()}
        return Stats("replay", {k: float(v) for k, v in values.items()}, counts)

    def write_snapshot(self) -> float:
        """Write the snapshot under the lock; returns the seconds it took."""
        start = time.monotonic()
        with self.lock:
            extra: dict[str, np.ndarray] = {
                "sampled": np.array([self.counters.sampled], dtype=np.int64)
            }
            if isinstance(self.sampler, PrioritizedSampler):
                extra["tree"] = self.sampler.tree.tree
                extra["max_priority"] = np.array([self.sampler.max_priority])
            snapshot.write(self.snapshot_path, self.store, extra)
        return time.monotonic() - start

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

    def serve(self, ready: threading.Event | None = None) -> None:
        """Run until :attr:`stop` is set (SIGTERM/SIGINT when run by :func:`main`)."""
        cfg = self.config.replay
        with zenoh.open(session_config(self.config.network)) as session:
            token = session.liveliness().declare_token(self.keys.alive("replay"))
            insert_q = session.declare_queryable(self.keys.insert, self._inserts.put)
            sample_q = session.declare_queryable(
                self.keys.sample, lambda q: self._samples.put((time.monotonic(), q))
            )
            status_q = session.declare_queryable(self.keys.status("replay"), self._status.put)
            prio_sub = session.declare_subscriber(
                self.keys.priorities, lambda s: self._priority_updates.put(s.payload.to_bytes())
            )
            stats_pub = session.declare_publisher(self.keys.stats)
            threads = [
                threading.Thread(
                    target=self._worker, args=(self._inserts, self.on_insert), daemon=True
                ),
                threading.Thread(
                    target=self._worker, args=(self._samples, self.on_sample), daemon=True
                ),
                threading.Thread(
                    target=self._worker, args=(self._status, self._on_status), daemon=True
                ),
                threading.Thread(target=self._priority_worker, daemon=True),
            ]
            for t in threads:
                t.start()
            log.info("replay of run %r serving (%d stored)", self.config.run.name, self.store.size)
            if ready is not None:
                ready.set()
            last_stats = last_snapshot = time.monotonic()
            while not self.stop.wait(POLL_S):
                now = time.monotonic()
                if now - last_stats >= cfg.stats_interval_s:
                    stats_pub.put(encode(self.stats()))
                    last_stats = now
                if now - last_snapshot >= cfg.snapshot_interval_s:
                    try:
                        log.info("snapshot written in %.2f s", self.write_snapshot())
                    except OSError as exc:  # e.g. a full disk: keep serving, try again later
                        log.error("snapshot failed: %s", exc)
                    last_snapshot = now
            with self.lock:
                self.lock.notify_all()
            for t in threads:
                t.join(timeout=5)
            seconds = self.write_snapshot()
            log.info("stopped: snapshot of %d transitions in %.2f s", self.store.size, seconds)
            del insert_q, sample_q, status_q, prio_sub, stats_pub, token  # closed with the session

    def _on_status(self, query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, encode(self.stats()))

    def request_stop(self, signum: int = 0, frame: FrameType | None = None) -> None:
        self.stop.set()


def main(config: Config, start_empty: bool = False) -> int:
    """``tfd replay``: serve until SIGTERM or Ctrl-C, then snapshot and exit."""
    run_dir = Path(config.run.root_dir) / config.run.name
    node = ReplayNode(config, run_dir / "replay.snap", start_empty)
    signal.signal(signal.SIGTERM, node.request_stop)
    signal.signal(signal.SIGINT, node.request_stop)
    node.serve()
    return 0
