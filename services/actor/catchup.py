"""When an actor asks the learner for its newest weights (``weights/latest``), with the clock
passed in.

Publications reach an actor without asking. It asks as well:

- when a session opens, before the first steps; a reopened session holding weights newer than
  ``fresh_s`` (the old session's last ask was answered) asks nothing;
- when a learner's liveliness token appears after the newest weights it holds (a partition
  healed, a learner restarted);
- when an outage of the outbox ends, unless the newest weights came within ``fresh_s``;
- when nothing came for ``refresh_s``.

After a trigger, an ask that ends or times out (``timeout_s``) with no weights is made again,
``retries`` times and ``retry_s`` apart at least, unless a publication comes first: the reply
of megabytes travels with DROP congestion control and can be lost right after a heal.

One ask is in flight at most; the caller holds it, and tells the schedule what became of it.

Example::

    schedule = CatchUp()
    trigger = schedule.trigger(now=5.0, outage=False, learner_back=True)
    plan = schedule.plan(now=5.0, trigger=trigger, in_flight=False)
    plan.ask  # True: a learner appeared after the weights held (none yet)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

log = logging.getLogger("tfd.actor")

WEIGHTS_REFRESH_S = 10.0  # with no publication for this long, an actor asks weights/latest
LATEST_TIMEOUT_S = 2.0  # an ask of weights/latest waits this long for its reply
# after a heal (or an outage), an ask that got no answer is made again, this many times, at
# least this far apart, before the WEIGHTS_REFRESH_S refresh
LATEST_RETRIES, LATEST_RETRY_S = 5, 1.0
# an outage's end or a reopened session's start asks unless the learner's newest weights came
# this recently: every actor of a host asks at once after a heal, each reply megabytes
FRESH_S = 2.0


@dataclass(frozen=True)
class Trigger:
    """What calls for an ask now: an outage that ended, a learner that came into view."""

    recovered: bool
    learner_back: bool


@dataclass(frozen=True)
class Plan:
    """What to do with the ask in flight (``drop`` it: it went before the link came back) and
    whether to send a new one."""

    drop: bool
    ask: bool


class CatchUp:
    """The ``weights/latest`` schedule of one actor (the module doc)."""

    def __init__(
        self,
        retries: int = LATEST_RETRIES,
        retry_s: float = LATEST_RETRY_S,
        fresh_s: float = FRESH_S,
        refresh_s: float = WEIGHTS_REFRESH_S,
        timeout_s: float = LATEST_TIMEOUT_S,
    ) -> None:
        self.retries, self.retry_s, self.fresh_s = retries, retry_s, fresh_s
        self.refresh_s, self.timeout_s = refresh_s, timeout_s
        self._applied_at = self._asked_at = self._current_at = -math.inf
        self._learner_seen_at = -math.inf
        self._was_outage = False
        self.tries = 0  # asks still to make until one is answered

    # ------------------------------------------------------------- what happened
    def applied(self, now: float) -> None:
        """Weights were applied (a publication, or an ask's reply)."""
        self._applied_at = self._current_at = now

    def answered(self, now: float) -> None:
        """An ask's reply held weights: applied or old news, the learner's newest is held."""
        self._current_at = now

    def asked(self, now: float) -> None:
        self._asked_at = now

    def learner_token(self, now: float) -> None:
        """A learner's liveliness token appeared."""
        self._learner_seen_at = now

    def holds_newest(self, now: float) -> bool:
        """Whether the learner's newest weights came within ``fresh_s``."""
        return now - self._current_at < self.fresh_s

    # ------------------------------------------------------------- a session's start
    def asks_at_start(self, now: float, reopened: bool) -> bool:
        """Whether a session's start asks (and waits for the reply)."""
        return not (reopened and self.holds_newest(now))

    def start_unanswered(self, reopened: bool) -> None:
        """A session's start ask brought no weights: a reopened session asks again from the
        step loop, as after an outage (the first session's learner may not be up yet)."""
        if reopened:
            self.tries = self.retries

    # ------------------------------------------------------------- the step loop
    def trigger(self, now: float, outage: bool, learner_back: bool) -> Trigger:
        """The triggers at ``now``: the outbox is in an ``outage`` or not, a learner's token
        appeared since the last call (``learner_back``)."""
        recovered = self._was_outage and not outage and not self.holds_newest(now)
        self._was_outage = outage
        # a token a session finds at its start is old news if the newest weights came since
        back = learner_back and self._current_at < self._learner_seen_at
        return Trigger(recovered, back)

    def plan(self, now: float, trigger: Trigger, in_flight: bool) -> Plan:
        """What to do, after the reply of the ask in flight (if any) was looked at."""
        if self._applied_at >= self._asked_at:
            self.tries = 0  # a publication came since the last ask
        drop = trigger.recovered or trigger.learner_back
        if drop:
            self.tries = self.retries
        stale = now - max(self._applied_at, self._asked_at) > self.refresh_s
        due = self.tries > 0 and now - self._asked_at >= self.retry_s
        ask = (drop or not in_flight) and (drop or due or stale)
        return Plan(drop and in_flight, ask)

    def timed_out(self, now: float) -> bool:
        """Whether the ask in flight has waited past ``timeout_s``."""
        return now - self._asked_at >= self.timeout_s

    def reply_taken(self, now: float, version: int) -> None:
        """The ask in flight brought weights (now at ``version``)."""
        if self.tries:
            log.info("weights/latest answered in %.2f s (ask %d of a catch-up): v%d",
                     now - self._asked_at, self.retries + 1 - self.tries, version)  # fmt: skip
        self.tries = 0

    def reply_missing(self, now: float, ended: bool) -> None:
        """The ask in flight ``ended`` (or timed out) with no weights: one try spent."""
        if self.tries:
            log.info("weights/latest: no weights for ask %d of a catch-up (%s after %.2f s)",
                     self.retries + 1 - self.tries, "ended" if ended else "unanswered",
                     now - self._asked_at)  # fmt: skip
        if self.tries == 1:
            log.warning("weights/latest unanswered %d times: asking again in %g s",
                        self.retries, self.refresh_s)  # fmt: skip
        self.tries = max(self.tries - 1, 0)
