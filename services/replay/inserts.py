"""The insert path: what the replay answers a decoded chunk, and what it keeps of it.

An acknowledgement (:class:`~common.wire.Ack`) is a promise that the chunk is kept through any
single process death, so :meth:`InsertPath.insert` answers one only after the chunk is in the
log (and fsynced with ``replay.fsync = "always"``, :meth:`Durability.commit`). In order:

1. **Range** (outside the lock): a chunk this run cannot hold raises ``WireError("range")``:
   more steps than ``actor.chunk_steps``, a robot beyond ``world.num_robots`` x
   ``actor.envs``, an actor id above ``replay.max_actor_id``, steps past ``world.max_steps``,
   or a frame that does not decode to the run's ``image_px`` square (every frame is
   decompressed once).
2. **Refusals** (under the lock, counted by reason): ``"incarnation"`` while another live
   process holds the actor id (:mod:`services.replay.claims`; the liveliness changes queued by
   :meth:`InsertPath.token` are applied first), ``"stale"`` below the incarnation's duplicate
   window (:mod:`services.replay.duplicates`).
3. **Rate limit**: an insert waits up to ``replay.throttle_reply_s`` for the rate limiter, then
   is answered :class:`~common.wire.Throttled` with a retry time from the sample rate (sent
   again, nothing stored). An actor's last chunks as it stops (``final``) are always admitted.
4. **Stop**: once the replay is stopping nothing more is stored or answered (the actor resends
   after a restart).
5. **Log**: the chunk's wire bytes are appended (:meth:`Durability.append`) before it is
   stored; a full disk answers :class:`~common.wire.Throttled` with reason ``"disk"`` and
   :data:`DISK_RETRY_MS` (nothing stored) and is said in the disk state; any other write
   error propagates (no answer).
6. **Store**: through :func:`~services.replay.durability.store_chunk`, the path a restore
   replays the log through; a duplicate is counted and acknowledged as one.
7. **Commit and ack**, outside the lock.
"""

from __future__ import annotations

import logging
import queue
import time

import numpy as np

from common.codec import CodecError, decompress_into
from common.config import Config
from common.diskspace import is_disk_full
from common.wire import Ack, Chunk, ErrorReply, Throttled, WireError
from services.replay.claims import ActorClaims
from services.replay.durability import Durability, store_chunk
from services.replay.table import ReplayTable

log = logging.getLogger("tfd.replay")
DISK_RETRY_MS = 1000  # a chunk the log had no space for is sent again after this

InsertAnswer = Ack | Throttled | ErrorReply  # an ErrorReply or Throttled goes as an error reply


class InsertPath:
    """The insert worker's rules (the module doc), over the replay's shared table."""

    def __init__(self, config: Config, table: ReplayTable, durability: Durability) -> None:
        self.config = config
        self.table = table
        self.durability = durability
        self.claims = ActorClaims(live_s=2 * config.network.timeout_s)
        self._tokens: queue.SimpleQueue[tuple[int, bool]] = queue.SimpleQueue()
        self._frame = np.empty((config.world.image_px,) * 2, dtype=np.uint8)  # range checks'

    def token(self, actor: int, held: bool) -> None:
        """An actor's liveliness token was declared (``held``) or released; any thread: it is
        queued and applied by the next insert."""
        self._tokens.put((actor, held))

    def insert(self, chunk: Chunk, payload: bytes) -> InsertAnswer | None:
        """The answer to ``chunk`` (``payload``: its wire bytes, as logged); ``None`` when the
        replay is stopping (no answer: the actor sends it again).

        Raises:
            WireError: ``"range"``, a chunk this run cannot hold (nothing of it is stored).
            OSError: the log cannot be written, nor for a full disk (no answer).
        """
        self.check_range(chunk)
        t = self.table
        with t.lock:
            refusal = self._refusal(chunk)
            if refusal is not None:
                t.counters.refused_by_reason[refusal.reason] += 1
                log.warning("refused a chunk (%s: %s)", refusal.reason, refusal.message)
                return refusal
            if not chunk.final:  # an actor's last chunks as it stops are always admitted
                throttled = self._throttle(chunk)
                if throttled is not None:
                    return throttled
            if t.stop.is_set():
                return None  # unacknowledged: the actor resends after a restart
            full = self._log(chunk, payload)
            if full is not None:
                return full
            ids = store_chunk(t.store, t.sampler, chunk)
            t.streams.seen((chunk.actor, chunk.incarnation, chunk.robot), time.monotonic())
            if ids is None:
                t.counters.duplicates += 1
            else:
                t.freshness.arrived(chunk, time.monotonic())
            t.lock.notify_all()
        self.durability.commit()
        return Ack(chunk.actor, chunk.seq, len(ids or []), ids is None)

    def check_range(self, chunk: Chunk) -> None:
        """Raise ``WireError("range")`` for a valid chunk this run cannot hold (the module doc);
        decodes every frame, so call it outside the lock."""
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

    def _refusal(self, chunk: Chunk) -> ErrorReply | None:
        """Under the lock, before the rate limiter and the log: why a valid chunk is refused
        (another live process holds its actor id, or it is below its incarnation's duplicate
        window), or ``None``. Liveliness changes queued since the last insert are applied first."""
        while True:
            try:
                self.claims.token(*self._tokens.get_nowait())
            except queue.Empty:
                break
        holder = self.claims.claim(chunk.actor, chunk.sender, time.monotonic())
        if holder is not None:
            return ErrorReply(
                "incarnation",
                f"actor id {chunk.actor} is held by another live process (incarnation "
                f"{holder:#x}); this sender is {chunk.sender:#x}",
            )
        if self.table.store.verdict(chunk) == "stale":
            return ErrorReply(
                "stale",
                f"chunk {chunk.seq} of actor {chunk.actor} incarnation {chunk.incarnation:#x} is "
                "below the duplicate filter's window: whether it is stored cannot be told",
            )
        return None

    def _throttle(self, chunk: Chunk) -> Throttled | None:
        """Under the lock: wait up to ``replay.throttle_reply_s`` for the rate limiter; if it
        still holds inserts back, :class:`Throttled` (instead of keeping the actor waiting past
        its timeout), else ``None``."""
        t, c = self.table, self.table.counters
        deadline = time.monotonic() + self.config.replay.throttle_reply_s
        c.insert_blocked_s += t.wait(
            lambda: (
                time.monotonic() >= deadline
                or t.limiter.can_insert(t.store.inserted, c.sampled, t.store.size)
            )
        )
        if t.stop.is_set() or t.limiter.can_insert(t.store.inserted, c.sampled, t.store.size):
            return None
        c.throttled += 1
        needed = t.limiter.samples_until_insert(t.store.inserted, c.sampled)
        rate = t.sample_rate.per_s(time.monotonic(), c.sampled)
        retry_s = min(max(needed / rate, 0.05), 1.0) if rate > 0 else 1.0
        return Throttled(chunk.actor, chunk.seq, int(1000 * retry_s))

    def _log(self, chunk: Chunk, payload: bytes) -> Throttled | None:
        """Under the lock: append the chunk to the log; on a full disk, :class:`Throttled`
        with reason ``"disk"`` (nothing stored: the actor sends it again), else ``None``.
        Another write error propagates (no ack)."""
        t = self.table
        try:
            self.durability.append(payload)
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            t.disk.say_failed(log, time.monotonic(), "log", t.run_dir)
            return Throttled(chunk.actor, chunk.seq, DISK_RETRY_MS, "disk")
        t.disk.say_written(log, time.monotonic(), "log")
        return None
