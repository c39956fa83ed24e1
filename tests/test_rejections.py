"""What a service counts of the payloads it refuses: per key, bounded, logged rate-limited."""

from __future__ import annotations

import logging

import pytest

from common.service import OTHER_KEYS, Rejections
from common.wire import MAX_COUNTED_KEYS, ViewerStatus, WireError, decode_status, encode


def test_refusals_are_counted_per_key_below_the_run_and_logged_once_per_key(
    caplog: pytest.LogCaptureFixture,
) -> None:
    counted = Rejections(logging.getLogger("tfd.test"), "tfd/run")
    with caplog.at_level(logging.WARNING, "tfd.test"):
        for _ in range(3):
            counted.count("tfd/run/replay/insert", WireError("malformed", "not msgpack"))
        counted.count("tfd/run/weights", "dtype torch.float16")
    assert counted.counts() == {"replay/insert": 3, "weights": 1}
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 2 and "replay/insert: malformed: not msgpack" in said[0]


def test_a_peer_naming_keys_without_end_cannot_grow_the_status_past_its_bound() -> None:
    counted = Rejections(logging.getLogger("tfd.test"), "tfd/run")
    for k in range(500):
        counted.count(f"tfd/run/replay/insert{k}*", "wildcard")
    counts = counted.counts()
    assert len(counts) == MAX_COUNTED_KEYS and counts[OTHER_KEYS] == 500 - MAX_COUNTED_KEYS + 1
    status = ViewerStatus(1, 0, counts)
    assert decode_status(encode(status)) == status  # still a valid status message
