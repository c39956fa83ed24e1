"""Wire messages: round trips, and every rejection reason with a message naming the field."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import pytest

from common.wire import (
    MAX_FRAME_BYTES,
    MAX_MESSAGE_BYTES,
    Ack,
    Chunk,
    ErrorReply,
    Frames,
    Keys,
    LearnerStatus,
    Poses,
    Priorities,
    ReplayStatus,
    Sample,
    SampleRequest,
    Throttled,
    ViewerStatus,
    WireError,
    decode,
    decode_status,
    encode,
)
from tests.conftest import actor_status


def chunk(first_step: int = 0, steps: int = 3, **kw: Any) -> Chunk:
    context = min(first_step, 3) + 1
    frames = [bytes([k + 1]) * 10 for k in range(context + steps)]
    fields: dict[str, Any] = {
        "actor": 2, "seq": 7, "robot": 1, "episode": 4, "first_step": first_step,
        "top": frames, "fpv": [f + b"f" for f in frames],
        "actions": np.arange(steps, dtype=np.uint8) % 3,
        "rewards": np.linspace(-1, 1, steps).astype(np.float32),
        "terminal": np.zeros(steps, dtype=bool),
    }  # fmt: skip
    return Chunk(**(fields | kw))


def test_chunk_round_trip() -> None:
    big = 2**63 - 1  # incarnations are int64 >= 0
    c = chunk(first_step=5, terminal=np.array([False, False, True]), incarnation=big, sender=9)
    back = decode(encode(c), Chunk)
    assert back.context == 4 and len(back.top) == 7 and back.ends_episode
    assert back.top == c.top and back.fpv == c.fpv
    assert np.array_equal(back.actions, c.actions) and np.array_equal(back.rewards, c.rewards)
    assert (back.actor, back.seq, back.robot, back.episode, back.first_step) == (2, 7, 1, 4, 5)
    assert (back.incarnation, back.sender) == (big, 9)


def test_other_round_trips() -> None:
    assert decode(encode(Ack(1, 2, 3, False)), Ack) == Ack(1, 2, 3, False)
    assert decode(encode(SampleRequest(32)), SampleRequest).batch == 32
    assert decode(encode(SampleRequest(8, 500, 7)), SampleRequest) == SampleRequest(8, 500, 7)
    assert decode(encode(Throttled(1, 2, 250)), Throttled) == Throttled(1, 2, 250)
    p = decode(encode(Priorities(np.array([4, 9]), np.array([0.5, 2.0], np.float32))), Priorities)
    assert p.ids.tolist() == [4, 9] and p.priorities.tolist() == [0.5, 2.0]
    s = ReplayStatus(
        40, 40, 32, 10.5, 8.0, 4096, 44, 1, 0.5, 0.0, 100, {"shape": 2}, 1.0, 2.0, 0.5, 1.5
    )
    assert decode(encode(s), ReplayStatus) == s
    assert decode(encode(ErrorReply("shape", "x")), ErrorReply) == ErrorReply("shape", "x")
    sample = Sample(
        ids=np.array([3, 8]), actions=np.array([0, 2]), rewards=np.array([1.0, -3.0], np.float32),
        terminal=np.array([False, True]), index=np.array([[0, 0, 0, 0, 1], [0, 1, 1, 1, 1]]),
        top=[b"a", b"b"], fpv=[b"c", b"d"], weights=np.array([1.0, 0.5], np.float32),
        versions=np.array([-1, 7], np.int32),
    )  # fmt: skip
    back = decode(encode(sample), Sample)
    assert back.index.tolist() == sample.index.tolist() and back.top == [b"a", b"b"]
    assert back.weights is not None and back.weights.tolist() == [1.0, 0.5]
    assert back.versions is not None and back.versions.tolist() == [-1, 7]
    unknown = decode(encode(dataclasses.replace(sample, versions=None)), Sample).versions
    assert unknown is not None and unknown.tolist() == [-1, -1]  # no versions: all unknown


def test_sample_versions_are_checked() -> None:
    sample = Sample(
        ids=np.array([1, 2]), actions=np.array([0, 1]), rewards=np.zeros(2, np.float32),
        terminal=np.zeros(2, bool), index=np.zeros((2, 5), np.int64), top=[b"a"], fpv=[b"b"],
        versions=np.array([3, 4], np.int32),
    )  # fmt: skip
    below = {"dtype": "<i4", "shape": [2], "data": np.array([3, -2], np.int32).tobytes()}
    wide = {"dtype": "<i8", "shape": [2], "data": np.array([3, 4]).tobytes()}
    short = {"dtype": "<i4", "shape": [1], "data": np.array([3], np.int32).tobytes()}
    for changed, reason in ((below, "field"), (wide, "dtype"), (short, "shape"), (None, "field")):
        with pytest.raises(WireError, match="sample(.|: missing field ')versions") as err:
            decode(tamper(encode(sample), versions=changed), Sample)
        assert err.value.reason == reason


def test_status_messages_round_trip_and_every_field_is_checked() -> None:
    replay = ReplayStatus(
        40, 40, 32, 10.5, 8.0, 4096, 44, 1, 0.5, 0.0, 100, {"shape": 2}, 1.0, 2.0, 0.5, 1.5
    )
    learner = LearnerStatus(12, 2, 3.5, 4, 0.25, 1.5, 1.5, 4.0, 0.75, 2.5)  # lag: versions, s
    learner = replace(
        learner, precision="bf16 (auto: fp32 9.00 ms, bf16 5.00 ms)", sessions_reopened=2
    )
    actor = replace(
        actor_status(3, 100, 2, -1, 50.0), precision="fp32 (as configured)",
        weights_applied_at=1_797_000_000.25, sessions_reopened=1,
        weights_arrived_at=1_797_000_000.125, incarnation=0x1234_5678_9ABC_DEF0,
    )  # fmt: skip
    viewer = ViewerStatus(drawn=10, dropped=1, rejected={"telemetry/poses": 2})
    for msg in (replay, learner, actor, viewer):
        assert decode(encode(msg), type(msg)) == msg and decode_status(encode(msg)) == msg
    assert (replay.service, learner.service, actor.service) == ("replay", "learner", "actor")
    unmeasured = decode_status(encode(LearnerStatus(0, 0, 0.0, 0, 0.0, 0.0)))
    assert isinstance(unmeasured, LearnerStatus)
    assert all(math.isnan(x) for x in (unmeasured.lag_versions_mean, unmeasured.lag_s_p95))
    with pytest.raises(WireError, match="expected one of replay_status") as err:
        decode_status(encode(Ack(1, 2, 3)))
    assert err.value.reason == "kind"
    for data, where in [
        (
            tamper(encode(replay), refused_by_reason={"timeout": 1}),
            "replay_status.refused_by_reason",
        ),
        (
            tamper(encode(replay), refused_by_reason={"shape": -1}),
            "replay_status.refused_by_reason",
        ),
        (tamper(encode(replay), size=1.5), "replay_status.size"),
        (tamper(encode(learner), loss="low"), "learner_status.loss"),
        (tamper(encode(learner), lag_s_p95="slow"), "learner_status.lag_s_p95"),
        (tamper(encode(learner), lag_versions_mean=None), "missing field 'lag_versions_mean'"),
        (tamper(encode(actor), weights_version=-2), "actor_status.weights_version"),
        (tamper(encode(actor), weights_applied_at="now"), "actor_status.weights_applied_at"),
        (tamper(encode(actor), sessions_reopened=-1), "actor_status.sessions_reopened"),
        (tamper(encode(actor), weights_arrived_at="soon"), "actor_status.weights_arrived_at"),
        (tamper(encode(actor), incarnation=-1), "actor_status.incarnation"),
        (tamper(encode(learner), sessions_reopened=1.5), "learner_status.sessions_reopened"),
        (tamper(encode(viewer), drawn=None), "viewer_status: missing field 'drawn'"),
    ]:
        with pytest.raises(WireError, match=where) as err:
            decode_status(data)
        assert err.value.reason == "field"


def test_telemetry_round_trips_and_rejections() -> None:
    poses = Poses(
        1, 2, 3, np.array([[0.5, -1.0, 3.0], [1.0, 2.0, 0.0]], np.float32),
        np.zeros((0, 3), np.float32), np.array([[1.0, 1.0], [-2.0, 0.5]], np.float32),
    )  # fmt: skip
    back = decode(encode(poses), Poses)
    assert (back.actor, back.episode, back.step) == (1, 2, 3)
    assert back.poses.tolist() == poses.poses.tolist() and back.movers.shape == (0, 3)
    assert back.targets.tolist() == poses.targets.tolist()
    one_target = {"dtype": "<f4", "shape": [1, 2], "data": bytes(8)}
    with pytest.raises(WireError, match="poses.targets"):
        decode(tamper(encode(poses), targets=one_target), Poses)
    nan = {"dtype": "<f4", "shape": [2, 3], "data": np.full(6, np.nan, np.float32).tobytes()}
    with pytest.raises(WireError, match="not finite"):
        decode(tamper(encode(poses), poses=nan), Poses)
    top = np.arange(2 * 8 * 8, dtype=np.uint8).reshape(2, 8, 8)
    frames = decode(encode(Frames(0, 1, 9, top, top[::-1].copy())), Frames)
    assert np.array_equal(frames.top, top) and np.array_equal(frames.fpv, top[::-1])
    with pytest.raises(WireError, match="frames.fpv"):
        decode(encode(Frames(0, 1, 9, top, top[:1].copy())), Frames)


def test_telemetry_bounds() -> None:
    f32 = np.float32
    none = Poses(0, 0, 0, np.zeros((0, 3), f32), np.zeros((0, 3), f32), np.zeros((0, 2), f32))
    with pytest.raises(WireError, match="poses.poses: 0 rows"):
        decode(encode(none), Poses)
    one = Poses(0, 0, 0, np.zeros((1, 3), f32), np.zeros((0, 3), f32), np.zeros((1, 2), f32))
    with pytest.raises(WireError, match="int64"):
        decode(tamper(encode(one), step=2**63), Poses)
    # a shape whose element count wraps around in int64 arithmetic, with 8 bytes of data
    wrap = {"dtype": "<f4", "shape": [6148914691236517206, 3], "data": bytes(8)}
    with pytest.raises(WireError, match="shape"):
        decode(tamper(encode(one), poses=wrap), Poses)
    big = np.zeros((1, 600, 600), np.uint8)
    with pytest.raises(WireError, match="at most 512"):
        decode(encode(Frames(0, 0, 0, big, big)), Frames)


def tamper(msg: bytes, **changes: Any) -> bytes:
    body = msgpack.unpackb(msg, raw=False)
    for key, value in changes.items():
        if value is None:
            del body[key]
        else:
            body[key] = value
    return bytes(msgpack.packb(body, use_bin_type=True))


GOOD = encode(chunk())


@pytest.mark.parametrize(
    "data,reason,where",
    [
        (b"\xc1\x00garbage", "malformed", "msgpack"),
        (msgpack.packb([1, 2, 3]), "malformed", "map"),
        (tamper(GOOD, v=99), "version", "99"),
        (tamper(GOOD, kind="ack"), "kind", "'ack'"),
        (tamper(GOOD, seq=None), "field", "chunk: missing field 'seq'"),
        (tamper(GOOD, seq=-1), "field", "chunk.seq"),
        (tamper(GOOD, incarnation=None), "field", "chunk: missing field 'incarnation'"),
        (tamper(GOOD, incarnation=-1), "field", "chunk.incarnation"),
        (tamper(GOOD, incarnation=2**63), "field", "chunk.incarnation"),
        (tamper(GOOD, sender="me"), "field", "chunk.sender"),
        (tamper(GOOD, truncated="no"), "field", "chunk.truncated"),
        (tamper(GOOD, top=[b"x"] * 3), "shape", "frames, expected 4"),
        (tamper(GOOD, top="frames"), "field", "chunk.top"),
        (tamper(GOOD, top=[b""] * 4), "field", "empty"),
        (tamper(GOOD, top=[b"x", b"", b"x", b"x"]), "field", "empty"),
        (tamper(GOOD, top=[b"x", b"x", "x", b"x"]), "field", "list of byte strings"),
        (tamper(GOOD, top=[b"x", b"x", b"x", 7]), "field", "list of byte strings"),
        (tamper(GOOD, top=[b"x"] * 3 + [bytes(MAX_FRAME_BYTES + 1)]), "field", "too large"),
        (
            tamper(GOOD, actions={"dtype": "<f8", "shape": [3], "data": bytes(24)}),
            "dtype",
            "chunk.actions",
        ),
        (
            tamper(GOOD, rewards={"dtype": "<f4", "shape": [4], "data": bytes(16)}),
            "shape",
            "chunk.rewards",
        ),
        (
            tamper(GOOD, rewards={"dtype": "<f4", "shape": [3], "data": bytes(5)}),
            "shape",
            "chunk.rewards",
        ),
        (
            tamper(GOOD, actions={"dtype": "|u1", "shape": [3], "data": bytes([0, 7, 1])}),
            "field",
            "action 7",
        ),
        (
            tamper(GOOD, terminal={"dtype": "|b1", "shape": [3], "data": bytes([1, 0, 0])}),
            "field",
            "last step",
        ),
        (b"\x00" * (MAX_MESSAGE_BYTES + 1), "oversized", "limit"),
    ],
)
def test_rejections(data: bytes, reason: str, where: str) -> None:
    with pytest.raises(WireError) as err:
        decode(data, Chunk)
    assert err.value.reason == reason
    assert where in str(err.value)


def test_sample_index_out_of_range_is_rejected() -> None:
    sample = Sample(
        ids=np.array([1]), actions=np.array([0]), rewards=np.zeros(1, np.float32),
        terminal=np.zeros(1, bool), index=np.array([[0, 0, 0, 0, 5]]), top=[b"a"], fpv=[b"b"],
    )  # fmt: skip
    with pytest.raises(WireError, match="frame index out of range"):
        decode(encode(sample), Sample)


def test_keys_are_namespaced_by_run() -> None:
    a, b = Keys("run-a"), Keys("run-b")
    assert a.insert == "tfd/run-a/replay/insert" and a.insert != b.insert
    assert a.alive("actor", 3) == "tfd/run-a/alive/actor/3"
    with pytest.raises(ValueError, match="key expression"):
        Keys("a/b")


def test_limits_of_sample_requests_and_priorities() -> None:
    with pytest.raises(WireError, match="sample_request.batch: 5000 > limit"):
        decode(encode(SampleRequest(5000)), SampleRequest)
    bad = Priorities(np.array([1, 2]), np.array([1.0, np.nan], np.float32))
    with pytest.raises(WireError, match="must be finite"):
        decode(encode(bad), Priorities)


def test_codecs_are_safe_across_threads() -> None:
    import threading

    from common.codec import compress, decompress

    frames = [
        np.random.default_rng(k).integers(0, 4, (64, 64), dtype=np.uint8) * 60 for k in range(8)
    ]
    failures: list[str] = []

    def work(k: int) -> None:
        for _ in range(300):
            for codec in ("zstd", "lz4"):
                if not np.array_equal(
                    decompress(compress(frames[k], codec), codec=codec), frames[k]
                ):
                    failures.append(codec)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert failures == []


def test_sample_actions_and_values_are_checked() -> None:
    sample = Sample(
        ids=np.array([1, 2]), actions=np.array([0, 1]), rewards=np.zeros(2, np.float32),
        terminal=np.zeros(2, bool), index=np.zeros((2, 5), np.int64), top=[b"a"], fpv=[b"b"],
    )  # fmt: skip
    wide = {"dtype": "|u1", "shape": [2], "data": bytes([0, 255])}
    nan = {"dtype": "<f4", "shape": [2], "data": np.array([0, np.nan], np.float32).tobytes()}
    for field, bad, said in (
        ("actions", wide, "action 255 is not 0, 1 or 2"),
        ("rewards", nan, "sample.rewards: not finite"),
        ("weights", nan, "sample.weights: not finite"),
    ):
        with pytest.raises(WireError, match=said):
            decode(tamper(encode(sample), **{field: bad}), Sample)
