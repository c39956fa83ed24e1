"""When an actor's session is to be closed and a new one opened, the outbox, its spool and the
simulators going on as they were: only a new session (a new Zenoh id, fresh routes at the
router) mends one the router no longer routes through.

Two findings reopen it, each logged:

- chunks are waiting to be sent and no reply of the replay's has come through the open Zenoh
  session for three ``network.timeout_s`` (:meth:`~common.bus.ReplayClient.silent_s`);
- the session is half there (:class:`~services.actor.halfopen.HalfOpenDetector`), which is also
  told here when the replay's token appears and when a transport opens.
"""

from __future__ import annotations

import logging
import time

from common.bus import ReplayClient
from services.actor.halfopen import HalfOpenDetector
from services.actor.outbox import Outbox

log = logging.getLogger("tfd.actor")


class SessionWatch:
    """The two findings of the module doc, for sessions of ``timeout_s``."""

    def __init__(self, timeout_s: float) -> None:
        self.half_open = HalfOpenDetector(timeout_s)

    def reopen_due(self, outbox: Outbox, replay: ReplayClient) -> bool:
        """True (logged) when the session open now is to be reopened."""
        return self._stuck(outbox, replay) or self._split(outbox)

    def _stuck(self, outbox: Outbox, replay: ReplayClient) -> bool:
        silent = replay.silent_s() if len(outbox) else None
        if silent is None:
            return False
        log.warning(
            "no answer from the replay for %.0f s through the open Zenoh session: reopening it "
            "(%d chunks buffered)", silent, len(outbox),
        )  # fmt: skip
        return True

    def _split(self, outbox: Outbox) -> bool:
        reopen = False
        for finding in self.half_open.check(time.monotonic(), outbox.last_outage):
            (log.warning if finding.reopen else log.info)("%s", finding.message)
            reopen = reopen or finding.reopen
        return reopen
