"""Spotting a session that is half there, with the clock passed in.

After a partition heals, a Zenoh client session can come back half there: its link returns but
the router took the reconnect into its stale transport, which sends no declarations again
(eclipse-zenoh/zenoh#2806), or the old TCP connection lived through the cut and resumes at its
next retransmission. Inserts may go through while the learner's token, its publications and
queries to this actor stay away. A new session mends it at once, so the actor reopens one
when :meth:`HalfOpenDetector.check` says so (:mod:`services.actor.session_watch`).

Two signs, each waited on for ``split_s`` (a link that comes back whole brings the replay's
liveliness token within a fraction of a second):

- the session's link came back as a new transport and the replay's token did not follow it;
- an outage of the outbox long enough for Zenoh's lease to close the link (``lease_s`` of
  silence, counted from the first unanswered insert, ``timeout_s`` before the outage began)
  ended, and the replay's token has not been seen since that silence began.

Each sign makes one reopen.

Example::

    watch = HalfOpenDetector(timeout_s=2.0)
    watch.transport_opened(now=100.0)
    watch.check(now=100.5, last_outage=None)  # [] : still within split_s
    watch.check(now=101.0, last_outage=None)  # [Finding(reopen=True, ...)]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

LEASE_S = 10.0  # Zenoh's link lease (its default, kept): this long silent closes a link
SPLIT_S = 1.0  # how long a reconnect or an outage's end waits for the replay's token


@dataclass(frozen=True)
class Finding:
    """What a check saw: ``reopen`` the session, or only a note (``message``) for the log."""

    reopen: bool
    message: str


class HalfOpenDetector:
    """Watches one actor's sessions for the signs of a half-open one (the module doc)."""

    def __init__(self, timeout_s: float, lease_s: float = LEASE_S, split_s: float = SPLIT_S):
        self.timeout_s, self.lease_s, self.split_s = timeout_s, lease_s, split_s
        self._replay_seen_at = -math.inf
        self._reconnected_at: float | None = None
        self._outage_checked: tuple[float, float] | None = None

    def session_opened(self) -> None:
        """A new session: no reconnect of it is pending."""
        self._reconnected_at = None

    def transport_opened(self, now: float) -> None:
        """A transport of the session opened after its first: a reconnect."""
        self._reconnected_at = now

    def replay_token(self, now: float) -> None:
        """The replay's liveliness token appeared to the session."""
        self._replay_seen_at = now

    def check(self, now: float, last_outage: tuple[float, float] | None) -> list[Finding]:
        """The findings at ``now``, given the outbox's last outage (its start and end)."""
        found = self._check_reconnect(now)
        if any(f.reopen for f in found):
            return found
        return found + self._check_outage(now, last_outage)

    def _check_reconnect(self, now: float) -> list[Finding]:
        back = self._reconnected_at
        if back is None:
            return []
        if self._replay_seen_at >= back:
            self._reconnected_at = None
            gap = self._replay_seen_at - back
            return [Finding(False, f"session whole: the replay's token {gap:.2f} s after the link")]
        if now - back < self.split_s:
            return []
        self._reconnected_at = None
        return [Finding(True, f"session half open: no replay token {now - back:.0f} s after the "
                              "link came back; reopening it")]  # fmt: skip

    def _check_outage(self, now: float, outage: tuple[float, float] | None) -> list[Finding]:
        if outage is None or outage == self._outage_checked:
            return []
        began, ended = outage
        silent_from = began - self.timeout_s  # its first unanswered insert
        if ended - silent_from < self.lease_s or self._replay_seen_at >= silent_from:
            self._outage_checked = outage  # too short to close a link, or the token came back
            return []
        if now - ended < self.split_s:
            return []
        self._outage_checked = outage
        return [Finding(True, f"session half open: no replay token after an outage of "
                              f"{ended - silent_from:.0f} s; reopening it")]  # fmt: skip
