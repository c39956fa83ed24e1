"""The actor's outbox as a state machine: back-pressure, outages and refusals, each driven by
the replay's answer (here a scripted insert function; the real replay is in
tests/test_actor_service.py)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from common.bus import ReplayError, ThrottledError
from common.wire import Ack, Chunk
from services.actor.outbox import Outbox


def chunk(seq: int) -> Chunk:
    return Chunk(
        actor=0, seq=seq, robot=0, episode=0, first_step=0, top=[b"t", b"t"], fpv=[b"f", b"f"],
        actions=np.zeros(1, np.uint8), rewards=np.zeros(1, np.float32),
        terminal=np.zeros(1, bool),
    )  # fmt: skip


class Replay:
    """Answers each insert as ``answer(chunk)`` says; records what it was sent."""

    def __init__(self, answer: Callable[[Chunk], str]) -> None:
        self.answer = answer
        self.sent: list[Chunk] = []

    def insert(self, c: Chunk) -> Ack:
        self.sent.append(c)
        kind = self.answer(c)
        if kind == "throttled":
            raise ThrottledError("throttled", 0.02)
        if kind == "timeout":
            raise ReplayError("no reply", timed_out=True)
        if kind in ("field", "stale", "incarnation"):  # refusals, by the replay's reason
            raise ReplayError(f"rejected ({kind}: ...)", reason=kind)
        return Ack(c.actor, c.seq, c.steps, kind == "duplicate")


def running(outbox: Outbox) -> tuple[threading.Event, threading.Thread]:
    halt = threading.Event()
    sender = threading.Thread(target=outbox.run, args=(halt,), daemon=True)
    sender.start()
    return halt, sender


def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_throttled_inserts_hold_the_step_loop_at_max_inflight_and_are_never_resends() -> None:
    admit = threading.Event()
    replay = Replay(lambda c: "ok" if admit.is_set() else "throttled")
    outbox = Outbox(replay.insert, max_inflight=2, outage_chunks=100, outage_s=60, retry_s=0.01)
    halt, sender = running(outbox)
    stop = threading.Event()
    done: list[int] = []

    def step_loop() -> None:
        for seq in range(6):
            outbox.put(chunk(seq), stop)
            done.append(seq)

    stepper = threading.Thread(target=step_loop, daemon=True)
    stepper.start()
    wait_for(lambda: outbox.state == "throttled" and len(done) == 2)
    time.sleep(0.3)
    assert len(done) == 2 and len(outbox) == 2, "the step loop waits for the limiter"
    admit.set()
    stepper.join(timeout=5)
    wait_for(lambda: len(outbox) == 0)
    halt.set()
    sender.join(timeout=5)
    c = outbox.counters
    assert done == list(range(6)) and c.chunks_sent == 6 and c.resends == 0
    assert c.throttled > 0 and c.throttled_s > 0 and c.waited_s > 0.2 and c.outage_s == 0
    assert outbox.state == "ok"
    acked = [s.seq for s in replay.sent if admit.is_set()]
    assert sorted(set(s.seq for s in replay.sent)) == list(range(6)) and acked[-1] == 5


def test_an_outage_keeps_stepping_and_drops_the_oldest_unsent_past_the_bounds() -> None:
    up = threading.Event()
    replay = Replay(lambda c: "ok" if up.is_set() else "timeout")
    outbox = Outbox(replay.insert, max_inflight=1, outage_chunks=3, outage_s=60, retry_s=0.01)
    halt, sender = running(outbox)
    stop = threading.Event()
    outbox.put(chunk(0), stop)
    wait_for(lambda: outbox.state == "outage")
    for seq in range(1, 8):  # would block at max_inflight=1 were it back-pressure
        outbox.put(chunk(seq), stop)
    assert len(outbox) == 3 and outbox.counters.dropped == 5
    up.set()
    wait_for(lambda: len(outbox) == 0)
    halt.set()
    sender.join(timeout=5)
    delivered = [s.seq for s in replay.sent[-3:]]
    assert delivered == [0, 6, 7], "the head on the wire and the newest are kept"
    assert outbox.counters.resends > 0 and outbox.counters.outage_s > 0
    assert outbox.counters.chunks_sent == 3


def test_an_outage_drops_chunks_older_than_the_age_bound() -> None:
    now = [0.0]
    replay = Replay(lambda c: "timeout")
    outbox = Outbox(
        replay.insert, max_inflight=1, outage_chunks=100, outage_s=10, retry_s=0.01,
        clock=lambda: now[0],
    )  # fmt: skip
    stop = threading.Event()
    outbox.state = "outage"
    for seq in range(5):  # put at 0, 6, 12, 18 and 24 s
        outbox.put(chunk(seq), stop)
        now[0] += 6.0
    # at 18 s seq 1 was 12 s old, at 24 s seq 2: dropped; the head (on the wire) stays
    assert outbox.counters.dropped == 2
    assert [e.chunk.seq for e in outbox._entries] == [0, 3, 4]


def test_the_end_of_an_outage_is_logged_with_its_whole_length(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Four unanswered sends, then an ack, each answer 5 s after the last: the outage runs from
    the first timeout (5 s) to the ack (25 s), and the log says 20 s, not the 5 s since the
    last resend."""
    caplog.set_level(logging.INFO, logger="tfd.actor")
    now, answers = [0.0], ["timeout"] * 4 + ["ok"]

    def answer(c: Chunk) -> str:
        now[0] += 5.0
        return answers.pop(0) if answers else "ok"

    replay = Replay(answer)
    outbox = Outbox(replay.insert, max_inflight=1, outage_chunks=10, outage_s=600, retry_s=0.01,
                    clock=lambda: now[0])  # fmt: skip
    halt, sender = running(outbox)
    outbox.put(chunk(0), threading.Event())
    wait_for(lambda: len(outbox) == 0)
    halt.set()
    sender.join(timeout=5)
    assert "replay accepting again after 20.0 s outage" in caplog.text
    assert outbox.counters.outage_s == 20.0


def test_refused_and_stale_chunks_are_dropped_not_resent_and_each_answer_is_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="tfd.actor")
    replay = Replay(lambda c: {0: "field", 1: "duplicate", 2: "stale"}.get(c.seq, "ok"))
    outbox = Outbox(replay.insert, max_inflight=4, outage_chunks=10, outage_s=60, retry_s=0.01)
    halt, sender = running(outbox)
    stop = threading.Event()
    for seq in range(4):
        outbox.put(chunk(seq), stop)
    wait_for(lambda: len(outbox) == 0)
    halt.set()
    sender.join(timeout=5)
    assert [s.seq for s in replay.sent] == [0, 1, 2, 3]
    c = outbox.counters
    assert (c.refused, c.stale, c.duplicates, c.chunks_sent, c.resends) == (1, 1, 1, 2, 0)
    said = caplog.text
    assert "replay refused chunk 0: rejected (field" in said
    assert "chunk 1 was already stored" in said
    assert "replay refused chunk 2 as stale" in said


def test_an_incarnation_refusal_stops_sending_and_keeps_the_chunks() -> None:
    replay = Replay(lambda c: "incarnation" if c.seq == 1 else "ok")
    outbox = Outbox(replay.insert, max_inflight=2, outage_chunks=10, outage_s=60, retry_s=0.01)
    _, sender = running(outbox)
    stop = threading.Event()
    for seq in range(4):  # would block at max_inflight=2 once sending stopped, were it not told
        outbox.put(chunk(seq), stop)
    wait_for(lambda: not sender.is_alive())
    assert outbox.conflict is not None and "incarnation" in outbox.conflict
    assert [s.seq for s in replay.sent] == [0, 1] and len(outbox) == 3  # kept for a later run
    assert (outbox.counters.refused, outbox.counters.chunks_sent) == (1, 1)


def test_drain_sends_what_is_left_as_final() -> None:
    replay = Replay(lambda c: "ok" if c.final else "throttled")
    outbox = Outbox(replay.insert, max_inflight=4, outage_chunks=10, outage_s=60, retry_s=0.01)
    halt, sender = running(outbox)
    stop = threading.Event()
    for seq in range(3):
        outbox.put(chunk(seq), stop)
    wait_for(lambda: outbox.state == "throttled")
    assert outbox.drain(5.0) == 0
    halt.set()
    sender.join(timeout=5)
    assert [s.seq for s in replay.sent if s.final] == [0, 1, 2]
    assert outbox.counters.chunks_sent == 3
