"""Between an actor's step loop and the replay: flow control, and a buffer for outages only.

The step loop :meth:`Outbox.put` s each finished chunk; the sender thread (:meth:`Outbox.run`)
inserts them one at a time, oldest first, with acknowledged queries. What happens depends on how
the replay answers:

- **acknowledged** (``ok``): the chunk is kept (the replay's promise) and forgotten here;
- **throttled** (the replay's rate limiter holds inserts back: it answers
  :class:`~common.wire.Throttled` at once, never by silence): the same chunk is sent again
  after the wait it names. Meanwhile the step loop may run at most ``max_inflight`` chunks ahead
  of what the replay has accepted: ``put`` blocks, so the actor steps no faster than the learner
  learns and every transition reaches the replay with the weights that just acted;
- **disk** (the replay's disk is full: it answers :class:`~common.wire.Throttled` with reason
  ``"disk"``): as throttled, the same chunk is sent again after the wait, with the step loop
  held to ``max_inflight``; the time counts as throttled. Not an outage: the session is kept;
- **no answer** (``outage``: the replay is down or cut off): chunks are kept for resending and
  the step loop goes on, so a short outage loses nothing; the buffer is bounded in chunks and in
  age, and past either bound the *oldest unsent* chunks are dropped and counted. Experience that
  old was chosen by stale weights and is worth little; stepping on (rather than pausing) keeps
  the newest experience ready for when the replay is back;
- **refused** (an error reply): logged and counted. A malformed chunk is dropped and never
  resent, and so is a ``stale`` one (below the replay's duplicate window: it cannot tell whether
  the chunk is stored), counted apart. An ``incarnation`` refusal (another live process holds
  this actor id) stops the sender with the chunk still here: :attr:`Outbox.conflict` says why,
  and the actor stops.

Log lines say each change of state, then once a minute how long it has lasted. ``drain`` marks
everything still here ``final`` (the replay admits those past its rate limiter) and waits a
bounded time for the acknowledgements.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from common.bus import ReplayError, ThrottledError
from common.wire import Ack, Chunk
from services.actor.spool import Spool

log = logging.getLogger("tfd.actor")
POLL_S = 0.1
# how often a step loop blocked on back-pressure calls its idle(): new weights are taken that
# soon (a 4 MB publication reaches an actor in ~10 ms; a 0.1 s poll would add up to 100 ms)
IDLE_POLL_S = 0.01
SUMMARY_EVERY_S = 60.0
RETRY_BOUNDS_S = (0.01, 2.0)  # a Throttled reply's wait, clamped


@dataclass
class OutboxCounters:
    chunks_sent: int = 0  # acknowledged
    transitions_sent: int = 0
    resends: int = 0  # sends after a chunk went unanswered
    duplicates: int = 0  # acknowledged as already stored (a resend whose first ack was lost)
    throttled: int = 0  # Throttled replies
    refused: int = 0  # chunks the replay refused: malformed (dropped) or the id held elsewhere
    stale: int = 0  # chunks the replay refused as below its duplicate window (dropped)
    dropped: int = 0  # unsent chunks dropped from a full outage buffer
    waited_s: float = 0.0  # the step loop blocked on back-pressure
    throttled_s: float = 0.0  # the sender in the throttled state
    outage_s: float = 0.0  # the sender in the outage state
    last_ack_at: float = math.nan  # the clock's time of the last acknowledgement


@dataclass
class _Entry:
    chunk: Chunk
    born: float  # monotonic time it was put
    kept: bool = False  # from an earlier run's spool: never dropped, never back-pressure


class Outbox:
    """Chunks not yet acknowledged, oldest first; thread-safe."""

    def __init__(
        self,
        insert: Callable[[Chunk], Ack],
        max_inflight: int,
        outage_chunks: int,
        outage_s: float,
        retry_s: float,
        clock: Callable[[], float] = time.monotonic,
        spool: Spool | None = None,
    ) -> None:
        self.insert = insert
        self.spool = spool
        self.max_inflight = max_inflight
        self.outage_chunks = outage_chunks
        self.outage_s = outage_s
        self.retry_s = retry_s
        self.clock = clock
        self.counters = OutboxCounters()
        self.state = "ok"  # "ok", "throttled", "disk" or "outage"
        self.conflict: str | None = None  # why sending stopped: another process holds the id
        self._entries: collections.deque[_Entry] = collections.deque()
        self._kept = 0  # entries from an earlier run's spool (see resume)
        self._cond = threading.Condition()
        self._final = False
        self._since = clock()  # when the state's time was last accounted
        self._summary = self._since
        self._entered = self._since  # when the state began
        self.last_outage: tuple[float, float] | None = None  # (began, ended) by the clock
        self._waiting_since: float | None = None  # the step loop blocked in put since then

    def __len__(self) -> int:
        return len(self._entries)

    # ----------------------------------------------------------------- the step loop's side
    def resume(self, chunks: list[Chunk]) -> None:
        """Queue the chunks an earlier run left in the spool, first and without waiting: they
        are already on disk, so they are never dropped by the outage buffer and do not count
        against ``max_inflight`` (the step loop steps while they drain)."""
        with self._cond:
            now = self.clock()
            self._entries.extendleft(_Entry(c, now, kept=True) for c in reversed(chunks))
            self._kept += len(chunks)
            self._cond.notify_all()

    def put(
        self,
        chunk: Chunk,
        stop: threading.Event,
        spooled: bool = False,
        idle: Callable[[], None] | None = None,
    ) -> None:
        """Queue ``chunk`` (first written to the spool, unless it came from there); under
        back-pressure first wait until fewer than ``max_inflight`` chunks are unacknowledged (or
        ``stop``), calling ``idle()`` (outside the lock) every :data:`IDLE_POLL_S` while it
        waits. In an outage never wait: drop the oldest unsent chunks beyond the buffer's bounds
        instead."""
        if self.spool is not None and not spooled:
            self.spool.add(chunk)
        with self._cond:
            self._waiting_since = start = self.clock()
            while (
                len(self._entries) - self._kept >= self.max_inflight
                and self.state != "outage"
                and self.conflict is None
                and not stop.is_set()
            ):
                self._cond.wait(IDLE_POLL_S if idle is not None else POLL_S)
                if idle is not None:
                    self._cond.release()
                    try:
                        idle()
                    finally:
                        self._cond.acquire()
            self._waiting_since = None
            self.counters.waited_s += self.clock() - start
            self._entries.append(_Entry(chunk, self.clock()))
            if self.state == "outage":
                self._trim()
            self._cond.notify_all()

    def _trim(self) -> None:
        """Drop the oldest unsent chunks (the head may be on the wire) past the bounds; those
        from an earlier run's spool stay."""
        now = self.clock()
        while True:
            oldest = next(
                (k for k in range(1, len(self._entries)) if not self._entries[k].kept), None
            )
            fresh = len(self._entries) - self._kept
            if oldest is None or not (
                fresh > self.outage_chunks or now - self._entries[oldest].born > self.outage_s
            ):
                return
            self._forget(self._entries[oldest].chunk)
            del self._entries[oldest]
            self.counters.dropped += 1
            if self.counters.dropped in (1, 10, 100) or self.counters.dropped % 1000 == 0:
                log.warning(
                    "outage buffer full (%d chunks or %.0f s): %d oldest unsent chunks dropped",
                    self.outage_chunks, self.outage_s, self.counters.dropped,
                )  # fmt: skip

    def totals(self) -> OutboxCounters:
        """The counters now, with the wait and the state in progress included."""
        with self._cond:
            now, c = self.clock(), dataclasses.replace(self.counters)
            if self._waiting_since is not None:
                c.waited_s += now - self._waiting_since
            if self.state in ("throttled", "disk"):
                c.throttled_s += now - self._since
            elif self.state == "outage":
                c.outage_s += now - self._since
            return c

    def drain(self, timeout_s: float) -> int:
        """Send what is left as ``final`` for at most ``timeout_s``; returns what is still
        unacknowledged then."""
        deadline = self.clock() + timeout_s
        with self._cond:
            self._final = True
            self._cond.notify_all()
            while self._entries and self.clock() < deadline:
                self._cond.wait(POLL_S)
            return len(self._entries)

    # ----------------------------------------------------------------- the sender
    def run(self, halt: threading.Event) -> None:
        """Send until ``halt`` (or a :attr:`conflict`): the sender thread's loop."""
        while not halt.is_set() and self.conflict is None:
            with self._cond:
                if not self._entries:
                    self._cond.wait(POLL_S)
                    continue
                chunk = self._entries[0].chunk
                final = self._final
            try:
                wait = self._send(dataclasses.replace(chunk, final=True) if final else chunk)
            except Exception:  # a sender that died would leave the actor stepping into a void
                log.exception("sending chunk %d failed; sending it again", chunk.seq)
                wait = self.retry_s
            if wait > 0:
                halt.wait(wait)

    def _send(self, chunk: Chunk) -> float:
        """One insert of the head chunk; returns how long to wait before the next one."""
        try:
            ack = self.insert(chunk)
        except ThrottledError as exc:
            self.counters.throttled += 1
            self._enter("disk" if exc.reason == "disk" else "throttled")
            return min(max(exc.retry_after_s, RETRY_BOUNDS_S[0]), RETRY_BOUNDS_S[1])
        except ReplayError as exc:
            if not exc.timed_out:  # refused: resending the same bytes would be refused again
                self._refused(chunk, exc)
                return 0.0
            self.counters.resends += 1
            if self._enter("outage"):
                log.warning("replay not answering (%s); %d chunks buffered", exc, len(self))
            with self._cond:
                self._trim()
            return self.retry_s
        self._enter("ok")
        self.counters.duplicates += int(ack.duplicate)
        if ack.duplicate:
            log.info("chunk %d was already stored (a resend after a lost ack)", chunk.seq)
        with self._cond:
            self.counters.chunks_sent += 1
            self.counters.transitions_sent += chunk.steps
            self.counters.last_ack_at = self.clock()
        self._pop()
        return 0.0

    def _refused(self, chunk: Chunk, exc: ReplayError) -> None:
        """Count and log a refusal; drop the chunk, unless another process holds the id."""
        if exc.reason == "incarnation":
            self.counters.refused += 1
            self.conflict = str(exc)
            log.error("replay refused chunk %d: %s (sending stops)", chunk.seq, exc)
            return
        if exc.reason == "stale":
            self.counters.stale += 1
            log.error("replay refused chunk %d as stale: %s (dropped)", chunk.seq, exc)
        else:
            self.counters.refused += 1
            log.error("replay refused chunk %d: %s (dropped)", chunk.seq, exc)
        self._pop()

    def _pop(self) -> None:
        with self._cond:
            entry = self._entries.popleft()
            self._kept -= entry.kept
            self._forget(entry.chunk)
            self._cond.notify_all()

    def _forget(self, chunk: Chunk) -> None:
        """``chunk`` is settled (stored, refused or dropped): never to be sent again."""
        if self.spool is not None:
            self.spool.done(chunk)

    def _enter(self, state: str) -> bool:
        """Account the time of the state left, log changes and minute summaries; True when the
        state changed."""
        now = self.clock()
        with self._cond:
            old, elapsed = self.state, now - self._since
            if old in ("throttled", "disk"):
                self.counters.throttled_s += elapsed
            elif old == "outage":
                self.counters.outage_s += elapsed
            self._since = now
            self.state = state
            self._cond.notify_all()
        if state != old:
            lasted, self._summary = now - self._entered, now
            if old == "outage":
                self.last_outage = (self._entered, now)
            self._entered = now
            if old != "ok" and state == "ok":
                log.info("replay accepting again after %.1f s %s", lasted, old)
            elif state == "throttled":
                log.info("replay throttling inserts: waiting for the learner")
            elif state == "disk":
                log.warning("replay's disk full: sending the chunk again until it has space")
            return True
        if state != "ok" and now - self._summary >= SUMMARY_EVERY_S:
            self._summary = now
            c = self.counters
            log.info(
                "still %s: %.0f s throttled, %.0f s outage, %d dropped, %d buffered",
                state, c.throttled_s, c.outage_s, c.dropped, len(self),
            )  # fmt: skip
        return False
