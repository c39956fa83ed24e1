"""``weights/latest`` in the dtype the asker acts in: an actor acting in bf16 asks with
``dtype=bf16`` and gets the learner's bfloat16 copy (half the bytes) once a publication made it,
float32 before; another dtype is refused and counted. A real learner node and a real actor node
answer and ask through a real Zenoh session."""

from __future__ import annotations

from pathlib import Path

import zenoh

from common import config as cfgmod
from common.wire import LATEST_DTYPE, Weights, decode
from services.actor.node import ActorNode
from services.learner.node import LearnerNode


def _config(tmp_path: Path, *overrides: str) -> cfgmod.Config:
    return cfgmod.load(
        preset="smoke", overrides=["run.name=latest", f"run.root_dir={tmp_path}", *overrides]
    )


def _ask(session: zenoh.Session, selector: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=2.0) if r.ok]


def test_the_learner_answers_bf16_to_who_asks_for_it_and_refuses_other_dtypes(
    tmp_path: Path, lone: zenoh.Session
) -> None:
    node = LearnerNode(_config(tmp_path))
    key = node.keys.weights_latest
    queryable = lone.declare_queryable(key, node.on_latest)
    assert _ask(lone, key) == [], "a version not yet durable is not answered"
    assert node.weights.reserve(node.weights.version)  # as its first publication does
    assert _ask(lone, key) == [node.weights.latest]
    assert _ask(lone, f"{key}?{LATEST_DTYPE}=bf16") == [node.weights.latest], (
        "none made yet: float32"
    )
    bf16 = node.weights.make_bf16()  # as the training loop's publication makes it
    assert _ask(lone, f"{key}?{LATEST_DTYPE}=bf16") == [bf16]
    assert _ask(lone, f"{key}?{LATEST_DTYPE}=float32") == [node.weights.latest]
    assert len(bf16) < 0.6 * len(node.weights.latest)
    assert decode(bf16, Weights).version == decode(node.weights.latest, Weights).version
    assert _ask(lone, f"{key}?{LATEST_DTYPE}=fp8") == [], "refused, unanswered"
    assert sum(node.rejected.counts().values()) == 1, node.rejected.counts()
    del queryable


def test_a_bf16_actor_asks_for_bf16_and_takes_them(tmp_path: Path, lone: zenoh.Session) -> None:
    learner = LearnerNode(_config(tmp_path))
    actor = ActorNode(_config(tmp_path, "actor.precision=bf16"), 0)
    try:
        asked: list[str | None] = []

        def on_latest(query: zenoh.Query) -> None:
            asked.append(query.parameters.get(LATEST_DTYPE))
            learner.on_latest(query)

        queryable = lone.declare_queryable(learner.keys.weights_latest, on_latest)
        assert learner.weights.reserve(learner.weights.version)  # as its first publication does
        learner.weights.make_bf16()
        replies = list(actor.weights.ask(lone))
        assert asked == ["bf16"]
        assert len(replies) == 1 and actor.weights.take_reply(replies[0])
        assert actor.counters.weights_version == learner.weights.version
        assert not actor.rejected.counts(), "bf16 weights taken by a bf16 policy"
        del queryable
    finally:
        actor.close()
