"""The replay's duplicate filter and actor-id claims, without sockets: exact within the window,
stale below it, bounded across incarnations; one live process per actor id."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.replay import snapshot
from services.replay.claims import ActorClaims
from services.replay.duplicates import (
    INCARNATIONS_KEPT,
    WINDOW_SEQS,
    DuplicateFilter,
    StaleChunkError,
)
from services.replay.storage import FrameStore
from tests.test_replay_core import chunk, stacks_by_id


def verdicts(seen: DuplicateFilter, seqs: range | list[int]) -> list[str]:
    return [seen.verdict(3, 0xA, s) for s in seqs]


def test_the_filter_is_exact_within_its_window() -> None:
    seen = DuplicateFilter()
    for seq in (0, 1, 2, 5, 6):  # 3 and 4 were dropped in an outage, or are still coming
        seen.add(3, 0xA, seq)
    assert verdicts(seen, range(8)) == ["duplicate"] * 3 + ["new"] * 2 + ["duplicate"] * 2 + ["new"]
    seen.add(3, 0xA, 4)  # a late arrival fills its gap
    assert verdicts(seen, [3, 4]) == ["new", "duplicate"]
    assert seen.verdict(3, 0xB, 0) == "new" and seen.verdict(4, 0xA, 0) == "new"
    assert seen.rows() == [(3, 0xA, 0, 7, [3])]  # a few integers: the gaps, not every seq


def test_below_the_window_a_chunk_is_stale_and_the_store_refuses_it() -> None:
    store = FrameStore(100)
    assert store.insert_chunk(chunk(0, 0, 2, incarnation=0xA)) == [0, 1]
    far = WINDOW_SEQS + 10  # the window is now [11, far]
    assert store.insert_chunk(chunk(far, 2, 1, incarnation=0xA)) == [2]
    assert store.verdict(chunk(10, 0, 1, incarnation=0xA)) == "stale"
    with pytest.raises(StaleChunkError, match="chunk 10 of actor 0 incarnation 0xa is below"):
        store.insert_chunk(chunk(10, 0, 1, incarnation=0xA))
    assert store.inserted == 3  # nothing of it stored
    assert store.verdict(chunk(11, 0, 1, incarnation=0xA)) == "new"  # in the window: exact
    assert store.verdict(chunk(far, 0, 1, incarnation=0xA)) == "duplicate"


def test_a_restarted_actor_loses_nothing_and_incarnations_never_share_a_stream() -> None:
    store = FrameStore(100)
    assert store.insert_chunk(chunk(0, 0, 3, incarnation=0xA)) == [0, 1, 2]
    # a second process with the same actor id, its seqs from 0 again: all new, and though its
    # (episode, first_step) is where the first one's stream stands, it opens its own stream
    assert store.insert_chunk(chunk(0, 3, 2, base=50, incarnation=0xB)) == [3, 4]
    assert store.insert_chunk(chunk(1, 3, 1, incarnation=0xA)) == [5]  # the first continues
    got = stacks_by_id(store)
    assert got[3] == ([50, 51, 52, 53], [51, 52, 53, 54])
    assert got[5] == ([0, 1, 2, 3], [1, 2, 3, 4])


def test_many_incarnations_stay_bounded() -> None:
    store = FrameStore(8)
    for k in range(30):  # an actor restarted 30 times, each leaving an episode open
        store.insert_chunk(chunk(0, 0, 2, incarnation=k))
        store.insert_chunk(chunk(1, 2, 2, incarnation=k))
        if k > 0:  # incarnation 0 goes on streaming: used recently, so kept
            store.insert_chunk(chunk(k + 1, k + 3, 1, incarnation=0))
    state = store.state()
    assert len(state.seen) == INCARNATIONS_KEPT
    assert {row[1] for row in state.seen} == {0, *range(30 - INCARNATIONS_KEPT + 1, 30)}
    assert len(state.windows) == len(state.streams) == INCARNATIONS_KEPT  # forgotten: closed
    # the 8 stored transitions and the open episodes' last 4 frames, not 4 frames per restart
    assert store.frames_held <= 8 + 4 + 4 * INCARNATIONS_KEPT


def test_the_filter_survives_a_snapshot(tmp_path: Path) -> None:
    store = FrameStore(100)
    for seq in (0, 2):
        store.insert_chunk(chunk(seq, 0, 1, incarnation=0xA))
    store.insert_chunk(chunk(0, 0, 1, actor=4, incarnation=2**63 - 1))
    snapshot.write(tmp_path / "replay.snap", store)
    back = snapshot.read(tmp_path / "replay.snap").store
    assert back.state().seen == store.state().seen
    assert [back.verdict(chunk(s, 0, 1, incarnation=0xA)) for s in range(4)] == [
        "duplicate", "new", "duplicate", "new",
    ]  # fmt: skip


def test_a_second_live_sender_is_refused_until_the_holder_is_gone() -> None:
    claims = ActorClaims(live_s=20.0)
    claims.token(3, held=True)
    assert claims.claim(3, sender=0xA, now=0.0) is None  # 0xA holds actor id 3
    assert claims.claim(3, sender=0xB, now=1.0) == 0xA  # refused: 0xA is live
    assert claims.claim(3, sender=0xA, now=15.0) is None
    assert claims.claim(3, sender=0xB, now=30.0) == 0xA  # 15 s of silence: still live
    claims.token(3, held=False)  # 0xA's process is gone: the claim ends at once
    claims.token(3, held=True)  # its successor's token
    assert claims.claim(3, sender=0xB, now=31.0) is None
    assert claims.claim(3, sender=0xA, now=32.0) == 0xB


def test_a_silent_holder_or_an_id_without_a_token_holds_nothing_against_others() -> None:
    claims = ActorClaims(live_s=20.0)
    claims.token(3, held=True)
    assert claims.claim(3, sender=0xA, now=0.0) is None
    assert claims.claim(3, sender=0xB, now=20.5) is None  # 0xA sent nothing for 20.5 s
    assert claims.claim(7, sender=1, now=0.0) is None  # no token for id 7 (hand-made inserts)
    assert claims.claim(7, sender=2, now=0.1) is None
