"""An actor's chunks on their way to the replay: the outbox, its spool and its sender thread.

Opened at the first session's start, after the actor checked its id is free (the spool is the
id's): chunks an earlier process of this id spooled and never delivered go first, resent under
this process's incarnation. At the stop the outbox is drained for ``actor.drain_s`` in all,
across session reopens; whatever is still unacknowledged then stays in the spool for the next
start. The outbox itself (:mod:`services.actor.outbox`) holds the back-pressure and outage rules.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from common.config import ActorConfig
from common.wire import Ack, Chunk
from services.actor.outbox import Outbox
from services.actor.spool import Spool, recover

log = logging.getLogger("tfd.actor")
DRAIN_STEP_S = 1.0  # the drain looks up (a session to reopen) at least this often


class Delivery:
    """The outbox and spool of one actor process (the module doc)."""

    def __init__(
        self, config: ActorConfig, spool_path: Path, incarnation: int,
        insert: Callable[[Chunk], Ack],
    ) -> None:  # fmt: skip
        self.config = config
        self.incarnation = incarnation
        spooled = recover(spool_path, config.spool_max_bytes)
        if spooled:
            log.info("%d chunks an earlier run left undelivered: sending them first", len(spooled))
        self.spool = Spool(spool_path, spooled)
        self.outbox = Outbox(
            insert, config.max_inflight_chunks, config.outage_buffer_chunks,
            config.outage_buffer_s, config.retry_s, spool=self.spool,
        )  # fmt: skip
        self._spooled = spooled
        self._halt = threading.Event()  # ends the sender, after the outbox is drained
        self._sender: threading.Thread | None = None
        self._drain_until: float | None = None  # once the stop's drain began

    def start(self) -> None:
        """Start the sender; what an earlier process spooled is queued first."""
        self._sender = threading.Thread(target=self.outbox.run, args=(self._halt,), daemon=True)
        self._sender.start()
        self.outbox.resume([dataclasses.replace(c, sender=self.incarnation) for c in self._spooled])
        self._spooled = []

    def drain(self, reopen: Callable[[], bool]) -> bool:
        """At the stop: deliver what is buffered until the drain's deadline (``drain_s`` from
        the first call); True as soon as ``reopen()`` says the session is to be reopened first
        (the drain goes on in the next session, to the same deadline)."""
        outbox = self.outbox
        if self._drain_until is None:
            self._drain_until = time.monotonic() + self.config.drain_s
            log.info("stopping: delivering %d buffered chunks (at most %g s)",
                     len(outbox), self.config.drain_s)  # fmt: skip
        while outbox.conflict is None and time.monotonic() < self._drain_until:
            if not outbox.drain(min(DRAIN_STEP_S, self._drain_until - time.monotonic())):
                break
            if reopen():
                return True
        return False

    def finish(self) -> None:
        """Stop the sender and close the spool: what is still unacknowledged stays in it."""
        left = len(self.outbox)
        if left:
            log.warning("%d chunks unacknowledged: kept in %s for the next start",
                        left, self.spool.path)  # fmt: skip
        self._halt.set()
        if self._sender is not None:
            self._sender.join(timeout=5)
        self.spool.close()
