"""An actor reopens a session that is half there after a cut: its link came back, or a long
outage ended, and the replay's liveliness token did not come back with it (a reconnect the
router took into its stale transport, eclipse-zenoh/zenoh#2806); and a session back after a
cut catches up on the learner's weights at once. The partition test in tests/multihost/ runs
the real thing; these pin the rules on a real node, a real outbox and a real Zenoh session."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
import zenoh

from common import config as cfgmod
from common.model import build_network, weights_to_bytes
from common.service import close_session
from common.wire import Ack, Chunk, Weights, encode
from services.actor.node import (
    FRESH_S,
    LATEST_RETRIES,
    LATEST_RETRY_S,
    LEASE_S,
    SPLIT_S,
    ActorNode,
)
from services.actor.outbox import Outbox


class _Event:
    """What the node reads of a Zenoh transport event or liveliness sample: its kind."""

    def __init__(self, kind: zenoh.SampleKind) -> None:
        self.kind = kind


def _never(chunk: Chunk) -> Ack:
    raise AssertionError("nothing is sent here")


@pytest.fixture
def actor() -> Iterator[ActorNode]:
    node = ActorNode(cfgmod.load(preset="smoke"), 0)
    node.outbox = Outbox(_never, max_inflight=1, outage_chunks=3, outage_s=60, retry_s=0.01)
    yield node
    node.env.close()


def test_a_link_back_without_the_replays_token_is_reopened_after_the_grace(
    actor: ActorNode,
) -> None:
    actor._on_transport(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    assert not actor._split(), "reopened before the token had SPLIT_S to come"
    assert actor._reconnected_at is not None
    actor._reconnected_at -= SPLIT_S  # as if SPLIT_S had passed
    assert actor._split()
    assert not actor._split(), "one reconnect, one reopen"


def test_a_link_back_with_the_replays_token_is_whole(actor: ActorNode) -> None:
    actor._on_transport(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    assert actor._reconnected_at is not None
    actor._reconnected_at -= SPLIT_S
    actor._on_replay_token(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    assert not actor._split()
    actor._on_transport(_Event(zenoh.SampleKind.DELETE))  # type: ignore[arg-type]
    assert actor._reconnected_at is None and not actor._split()  # a link that went is no sign


def test_a_long_outage_that_ended_without_the_token_is_reopened_once(actor: ActorNode) -> None:
    assert actor.outbox is not None
    timeout = actor.config.network.timeout_s
    ended = time.monotonic() - SPLIT_S
    actor._replay_seen_at = ended - 60  # the token was last seen long before the outage
    actor.outbox.last_outage = (ended - max(LEASE_S - timeout, 0) - 1, ended)
    assert actor._split()
    assert not actor._split(), "one outage, one reopen"


@pytest.mark.parametrize("why", ["short", "token back"])
def test_a_short_outage_or_one_the_token_came_back_from_is_whole(
    actor: ActorNode, why: str
) -> None:
    assert actor.outbox is not None
    timeout = actor.config.network.timeout_s
    ended = time.monotonic() - SPLIT_S
    actor._replay_seen_at = ended - 60
    if why == "short":  # silence shorter than the lease: no link was given up
        actor.outbox.last_outage = (ended - (LEASE_S - timeout) + 1, ended)
    else:
        actor.outbox.last_outage = (ended - LEASE_S, ended)
        actor._on_replay_token(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    assert not actor._split()


# ---------------------------------------------------------------- catching up on weights
# ``lone`` (tests/conftest.py): a real Zenoh session with nobody else, so every ask of
# weights/latest ends unanswered unless a test declares a queryable on it


def test_a_reopened_session_that_got_no_weights_at_its_start_keeps_asking(
    actor: ActorNode, lone: zenoh.Session
) -> None:
    actor._fetch_latest(lone)  # the first session: a learner may simply not be up yet
    assert actor._latest_tries == 0
    actor._fetch_latest(lone, catch_up=True)
    assert actor._latest_tries == LATEST_RETRIES
    actor._weights_asked -= LATEST_RETRY_S  # as if a retry's spacing had passed
    actor._refresh_weights(lone)
    assert actor._latest is not None, "the step loop asked again"


def test_a_reopened_session_holding_the_newest_weights_asks_nothing(
    actor: ActorNode, lone: zenoh.Session
) -> None:
    actor._current_at = time.monotonic()  # the old session's last ask was answered just now
    actor._fetch_latest(lone, catch_up=True)
    assert actor._weights_asked == -math.inf and actor._latest_tries == 0
    actor._current_at -= FRESH_S
    actor._fetch_latest(lone, catch_up=True)
    assert actor._weights_asked > -math.inf, "weights older than FRESH_S: asked"


def test_a_learner_token_asks_unless_weights_came_since_it_appeared(
    actor: ActorNode, lone: zenoh.Session
) -> None:
    actor._on_learner_token(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    actor._weights_at = actor._weights_asked = time.monotonic()  # taken since the token
    actor._current_at = actor._weights_at
    actor._refresh_weights(lone)
    assert actor._latest is None and actor._latest_tries == 0, "old news: no ask"
    actor._on_learner_token(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    actor._refresh_weights(lone)  # a token newer than the weights held
    assert actor._latest is not None and actor._latest_tries == LATEST_RETRIES


def test_an_outage_end_asks_unless_the_newest_weights_just_came(
    actor: ActorNode, lone: zenoh.Session
) -> None:
    actor._was_outage = True  # the outbox was in an outage and is not now: it ended
    actor._weights_at = actor._weights_asked = actor._current_at = time.monotonic()
    actor._refresh_weights(lone)  # a reopened session's ask was answered just now
    assert actor._latest is None and actor._latest_tries == 0, "asked twice for the same"
    actor._was_outage = True
    actor._current_at -= FRESH_S  # the weights held are from before the cut
    actor._refresh_weights(lone)
    assert actor._latest is not None and actor._latest_tries == LATEST_RETRIES


def test_a_reply_of_weights_already_held_counts_as_current(
    actor: ActorNode, lone: zenoh.Session
) -> None:
    tensors = weights_to_bytes(build_network(actor.config.learner.variant))
    actor.on_weights(Weights(3, 30, actor.config.learner.variant, tensors, incarnation=1))
    applied_at = actor._current_at
    payload = encode(Weights(3, 30, actor.config.learner.variant, tensors, incarnation=1))
    queryable = lone.declare_queryable(
        actor.keys.weights_latest, lambda q: q.reply(actor.keys.weights_latest, payload)
    )
    replies = list(actor._ask_latest(lone))
    assert replies and actor._take_latest(replies[0])
    assert actor.counters.weights_version == 3, "old news is not applied again"
    assert actor._current_at > applied_at, "but the learner's newest is known to be held"
    actor._on_learner_token(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    actor._learner_seen_at = applied_at  # the token came before that reply
    actor._refresh_weights(lone)
    assert actor._latest is None, "a token older than the reply asks nothing"
    del queryable


def test_a_learner_back_replaces_an_ask_sent_before(actor: ActorNode, lone: zenoh.Session) -> None:
    held: list[zenoh.Query] = []  # a learner that never answers: each ask stays in flight
    queryable = lone.declare_queryable(actor.keys.weights_latest, held.append)
    actor._weights_at = time.monotonic()
    in_flight = actor._latest = actor._ask_latest(lone)  # sent into the cut, say
    actor._on_learner_token(_Event(zenoh.SampleKind.PUT))  # type: ignore[arg-type]
    actor._refresh_weights(lone)
    assert actor._latest is not None and actor._latest is not in_flight
    deadline = time.monotonic() + 1.0  # within LATEST_TIMEOUT_S: not the first ask's timeout
    while len(held) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)  # the queryable's callback runs on Zenoh's thread
    assert len(held) == 2, "the learner got the first ask and a new one"
    del held[:], queryable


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
