"""Thread priorities (common.cpu): a lowered thread is the only one lowered, it stays there, and
the learner's prefetch threads run at ``nice`` below their creator."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import pytest

from common.bus import Prefetcher, ReplayError
from common.cpu import lower_priority, nice_now
from common.wire import Sample


def in_thread(work: Callable[[], None]) -> None:
    t = threading.Thread(target=work)
    t.start()
    t.join(timeout=10)


def test_only_the_calling_thread_is_lowered_and_it_stays_lowered() -> None:
    base, seen = nice_now(), {}

    def work() -> None:
        lower_priority(base, 3, "the test's thread")
        seen["lowered"] = nice_now()
        lower_priority(base, 3, "the test's thread")  # again: the same value, not 3 more
        lower_priority(base, 0, "the test's thread")  # 0 never raises it back (it cannot)
        seen["again"] = nice_now()
        lower_priority(base, 40, "the test's thread")
        seen["capped"] = nice_now()

    in_thread(work)
    assert seen == {"lowered": base + 3, "again": base + 3, "capped": 19}
    assert nice_now() == base  # this thread, which started it, is untouched


def test_a_refused_change_is_logged_and_the_work_goes_on(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError("not allowed here")

    monkeypatch.setattr("common.cpu.os.setpriority", refuse)
    with caplog.at_level(logging.WARNING, logger="tfd.cpu"):
        lower_priority(nice_now(), 5, "the step loop")
    assert "the step loop keeps its priority: nice" in caplog.text
    assert "not allowed here" in caplog.text


def test_prefetch_threads_fetch_at_nice_below_their_creator() -> None:
    base, seen = nice_now(), []

    def fetch(rows: int) -> Sample:  # called on the prefetch thread
        seen.append(nice_now())
        raise ReplayError("replay/sample: no answer", timed_out=True)

    prefetch = Prefetcher(fetch, 8, 0.99, 64, "zstd", depth=2, nice=4)
    try:
        deadline = time.monotonic() + 10
        while len(seen) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        prefetch.close()
    assert seen and set(seen) == {base + 4}
    assert nice_now() == base
