"""The actor id claim rule (services/actor/claim.py) by value; tests/test_join.py and the
multihost tests claim ids through real sessions."""

from __future__ import annotations

from services.actor.claim import choose_id, wins


def test_the_preferred_id_when_free_else_the_lowest_free() -> None:
    assert choose_id(set(), 7, None) == 0
    assert choose_id({0, 1, 3}, 7, None) == 2
    assert choose_id({0, 1, 3}, 7, 5) == 5
    assert choose_id({0, 1, 3}, 7, 3) == 2, "a taken preference is not kept"
    assert choose_id(set(range(8)), 7, None) is None


def test_the_smallest_nonce_keeps_the_id() -> None:
    assert wins(5, [5])
    assert wins(5, [])
    assert wins(5, [5, 9])
    assert not wins(9, [5, 9])
