"""The rules an actor reopens a session by and catches up on weights by, tested by value with
the clock passed in: a session half there after a cut (its link came back, or a long outage
ended, and the replay's liveliness token did not come back with it: a reconnect the router took
into its stale transport, eclipse-zenoh/zenoh#2806), and a session back after a cut asking for
the learner's newest weights. The partition test in tests/multihost/ runs the real thing."""

from __future__ import annotations

import pytest
import zenoh

from common.service import close_session
from services.actor.catchup import (
    FRESH_S,
    LATEST_RETRIES,
    LATEST_RETRY_S,
    LATEST_TIMEOUT_S,
    WEIGHTS_REFRESH_S,
    CatchUp,
)
from services.actor.halfopen import LEASE_S, SPLIT_S, HalfOpenDetector

TIMEOUT_S = 2.0  # network.timeout_s: an outage begins this long after the first silent insert
T0 = 1000.0  # a moment on the monotonic clock


def reopens(watch: HalfOpenDetector, now: float, outage: tuple[float, float] | None) -> bool:
    return any(f.reopen for f in watch.check(now, outage))


# ---------------------------------------------------------------- a session half there
def test_a_link_back_without_the_replays_token_is_reopened_after_the_grace() -> None:
    watch = HalfOpenDetector(TIMEOUT_S)
    watch.transport_opened(T0)
    assert not reopens(watch, T0 + SPLIT_S / 2, None), "reopened before the token had time"
    assert reopens(watch, T0 + SPLIT_S, None)
    assert not reopens(watch, T0 + 2 * SPLIT_S, None), "one reconnect, one reopen"


def test_a_link_back_with_the_replays_token_is_whole() -> None:
    watch = HalfOpenDetector(TIMEOUT_S)
    watch.transport_opened(T0)
    watch.replay_token(T0 + 0.1)
    found = watch.check(T0 + SPLIT_S, None)
    assert [f.reopen for f in found] == [False] and "session whole" in found[0].message
    assert watch.check(T0 + 2 * SPLIT_S, None) == []


def test_a_new_session_forgets_a_reconnect_of_the_old_one() -> None:
    watch = HalfOpenDetector(TIMEOUT_S)
    watch.transport_opened(T0)
    watch.session_opened()
    assert watch.check(T0 + SPLIT_S, None) == []


def test_a_long_outage_that_ended_without_the_token_is_reopened_once() -> None:
    watch = HalfOpenDetector(TIMEOUT_S)
    watch.replay_token(T0 - 60)  # the token was last seen long before the outage
    ended = T0
    outage = (ended - max(LEASE_S - TIMEOUT_S, 0) - 1, ended)
    assert not reopens(watch, ended + SPLIT_S / 2, outage), "the token may still come"
    assert reopens(watch, ended + SPLIT_S, outage)
    assert not reopens(watch, ended + 2 * SPLIT_S, outage), "one outage, one reopen"


@pytest.mark.parametrize("why", ["short", "token back"])
def test_a_short_outage_or_one_the_token_came_back_from_is_whole(why: str) -> None:
    watch = HalfOpenDetector(TIMEOUT_S)
    watch.replay_token(T0 - 60)
    ended = T0
    if why == "short":  # silence shorter than the lease: no link was given up
        outage = (ended - (LEASE_S - TIMEOUT_S) + 1, ended)
    else:
        outage = (ended - LEASE_S, ended)
        watch.replay_token(ended - 1)
    assert not reopens(watch, ended + SPLIT_S, outage)


# ---------------------------------------------------------------- catching up on weights
def step(schedule: CatchUp, now: float, outage: bool = False, back: bool = False,
         in_flight: bool = False) -> tuple[bool, bool]:  # fmt: skip
    """One turn of the step loop: (drop the ask in flight, ask now)."""
    plan = schedule.plan(now, schedule.trigger(now, outage, back), in_flight)
    return plan.drop, plan.ask


def test_the_first_session_asks_and_a_reopened_one_without_weights_keeps_asking() -> None:
    schedule = CatchUp()
    assert schedule.asks_at_start(T0, reopened=False)
    schedule.asked(T0)
    schedule.start_unanswered(reopened=False)  # the first session: a learner may not be up yet
    assert schedule.tries == 0
    schedule.start_unanswered(reopened=True)
    assert schedule.tries == LATEST_RETRIES
    assert step(schedule, T0 + LATEST_RETRY_S / 2) == (False, False), "retries are spaced"
    assert step(schedule, T0 + LATEST_RETRY_S) == (False, True), "the step loop asks again"


def test_a_reopened_session_holding_the_newest_weights_asks_nothing() -> None:
    schedule = CatchUp()
    schedule.answered(T0)  # the old session's last ask was answered just now
    assert not schedule.asks_at_start(T0 + FRESH_S / 2, reopened=True)
    assert schedule.asks_at_start(T0 + FRESH_S, reopened=True), "older than FRESH_S: asked"
    assert schedule.asks_at_start(T0, reopened=False), "a first session always asks"


def test_a_learner_token_asks_unless_weights_came_since_it_appeared() -> None:
    schedule = CatchUp()
    schedule.learner_token(T0)
    schedule.asked(T0 + 0.1)
    schedule.applied(T0 + 0.1)  # taken since the token
    assert step(schedule, T0 + 0.2, back=True) == (False, False), "old news: no ask"
    assert schedule.tries == 0
    schedule.learner_token(T0 + 0.3)  # a token newer than the weights held
    assert step(schedule, T0 + 0.3, back=True) == (False, True)
    assert schedule.tries == LATEST_RETRIES


def test_an_outage_end_asks_unless_the_newest_weights_just_came() -> None:
    schedule = CatchUp()
    schedule.asked(T0)
    schedule.applied(T0)
    step(schedule, T0, outage=True)
    assert step(schedule, T0 + 0.1) == (False, False), "a reopen's ask answered just now"
    step(schedule, T0 + 0.2, outage=True)
    assert step(schedule, T0 + FRESH_S) == (False, True), "the weights held are from before"
    assert schedule.tries == LATEST_RETRIES


def test_a_learner_back_replaces_an_ask_sent_before() -> None:
    schedule = CatchUp()
    schedule.applied(T0)
    schedule.asked(T0 + 0.1)  # sent into the cut, say; still in flight
    schedule.learner_token(T0 + 0.2)
    assert step(schedule, T0 + 0.2, back=True, in_flight=True) == (True, True)


def test_nothing_for_the_refresh_period_asks_once_in_flight_or_not() -> None:
    schedule = CatchUp()
    schedule.applied(T0)
    schedule.asked(T0)
    assert step(schedule, T0 + WEIGHTS_REFRESH_S) == (False, False)
    assert step(schedule, T0 + WEIGHTS_REFRESH_S + 0.1) == (False, True)
    assert step(schedule, T0 + WEIGHTS_REFRESH_S + 0.1, in_flight=True) == (False, False)


def test_unanswered_asks_spend_the_retries_then_wait_for_the_refresh(
    caplog: pytest.LogCaptureFixture,
) -> None:
    schedule = CatchUp()
    schedule.start_unanswered(reopened=True)
    now = T0
    for _ in range(LATEST_RETRIES):
        schedule.asked(now)
        assert not schedule.timed_out(now + LATEST_TIMEOUT_S / 2)
        assert schedule.timed_out(now + LATEST_TIMEOUT_S)
        now += LATEST_TIMEOUT_S
        schedule.reply_missing(now, ended=False)
    assert schedule.tries == 0
    assert f"unanswered {LATEST_RETRIES} times" in caplog.text
    assert step(schedule, now + LATEST_RETRY_S) == (False, False), "no retry left"


def test_a_reply_with_weights_ends_the_catch_up() -> None:
    schedule = CatchUp()
    schedule.start_unanswered(reopened=True)
    schedule.asked(T0)
    schedule.reply_taken(T0 + 0.5, version=3)
    assert schedule.tries == 0


# ---------------------------------------------------------------- closing a session to reopen it
class _Refusing:
    """A session's ``close`` as Zenoh's binding answers while another thread's call on the
    session is under way, ``refusals`` times (the race itself could not be provoked at will)."""

    def __init__(self, refusals: int, message: str = "Already borrowed") -> None:
        self.refusals, self.message, self.closed = refusals, message, False

    def close(self) -> None:
        if self.refusals:
            self.refusals -= 1
            raise RuntimeError(self.message)
        self.closed = True


def test_a_close_refused_while_another_call_is_under_way_is_tried_again() -> None:
    busy = _Refusing(3)
    close_session(busy, retry_s=2.0)  # type: ignore[arg-type]
    assert busy.closed and busy.refusals == 0
    with pytest.raises(RuntimeError, match="borrowed"):  # for a while, not for ever
        close_session(_Refusing(10**6), retry_s=0.05)  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="something else"):  # other errors are not retried
        close_session(_Refusing(1, "something else"))  # type: ignore[arg-type]


def test_a_real_session_is_closed(lone: zenoh.Session) -> None:
    close_session(lone)
    assert lone.is_closed()
