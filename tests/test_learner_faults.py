"""A learner among bad data: non-finite updates are skipped (and too many in a row stop it, its
last good checkpoint kept), bad sample replies and bad episode messages are skipped and counted,
the episode queue is bounded. The service test runs a real learner node against a real Zenoh
session that plays the replay and an actor."""

from __future__ import annotations

import dataclasses
import math
import queue
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from bench.harness import free_port, wait_alive
from bench.learner_bench import resident_batch
from common import config as cfgmod
from common.batch import Batch
from common.bus import Prefetcher, ReplayError, session_config
from common.codec import CodecError, compress
from common.config import ConfigError, LearnerConfig, NetworkConfig
from common.run_record import RunPaths
from common.wire import EpisodeEnd, Keys, LearnerStatus, Sample, Weights, decode, encode
from services.learner import checkpoint, keeper
from services.learner import node as learner_node
from services.learner.checkpoint import CheckpointError
from services.learner.update import BadUpdatesError, Learner
from services.replay.sampler import PrioritizedSampler
from tests.test_learner import saved_twice
from tests.test_learner_service import status_of, wait_for

CFG = LearnerConfig(learning_rate=1e-3, target_sync_updates=2, max_bad_updates=3)
ROWS = 8


def state(learner: Learner) -> list[torch.Tensor]:
    """Every tensor an update can change: both networks and Adam's moments and steps."""
    tensors = [t.detach().clone() for t in learner.online.parameters()]
    tensors += [t.detach().clone() for t in learner.target.parameters()]
    for per_param in learner.optimizer.state.values():
        tensors += [v.clone() for v in per_param.values() if isinstance(v, torch.Tensor)]
    return tensors


def bit_identical(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    """Equal bit for bit (NaN included, which ``torch.equal`` calls unequal)."""
    return len(a) == len(b) and all(
        x.dtype == y.dtype and torch.equal(x.view(torch.int32), y.view(torch.int32))
        for x, y in zip(a, b, strict=True)
    )


def poke(param: torch.Tensor, value: float) -> None:
    """Set one element of ``param`` (of any layout) to ``value``."""
    with torch.no_grad():
        param[(0,) * param.dim()] = value


def nan_rewards(batch: Batch) -> Batch:
    return dataclasses.replace(batch, rewards=torch.full_like(batch.rewards, math.nan))


@pytest.mark.parametrize("max_grad_norm", [0.0, 10.0])
@pytest.mark.parametrize("poison", ["rewards", "weights", "gradient"])
def test_a_non_finite_update_is_skipped_and_changes_nothing(
    poison: str, max_grad_norm: float
) -> None:
    learner = Learner(dataclasses.replace(CFG, max_grad_norm=max_grad_norm))
    batch = resident_batch(4)
    assert learner.update(batch).applied and learner.updates == 1  # Adam holds moments now
    bad, hook = batch, None
    first = next(learner.online.parameters())
    if poison == "rewards":
        bad = nan_rewards(batch)
    elif poison == "weights":
        poke(first, math.nan)
    else:  # a finite loss whose gradient overflows
        hook = first.register_hook(lambda g: g * math.inf)  # type: ignore[no-untyped-call]
    before = state(learner)
    result = learner.update(bad)
    if hook is not None:
        assert math.isfinite(result.loss)  # only the gradient norm tells
        hook.remove()
    assert not result.applied
    assert bit_identical(state(learner), before)  # no step, and the target did not sync
    assert learner.updates == 1 and learner.skipped_updates == 1 and learner.bad_streak == 1
    assert all(p.grad is None for p in learner.online.parameters())  # dropped, not carried


def test_max_bad_updates_in_a_row_stop_and_a_good_update_resets_the_count() -> None:
    learner, batch = Learner(CFG), resident_batch(4)
    bad = nan_rewards(batch)
    for _ in range(2):
        assert not learner.update(bad).applied
    assert learner.update(batch).applied and learner.bad_streak == 0
    for _ in range(2):
        assert not learner.update(bad).applied
    assert learner.bad_streak == 2
    with pytest.raises(BadUpdatesError, match=r"3 updates in a row.*learner\.max_bad_updates = 3"):
        learner.update(bad)
    assert learner.skipped_updates == 5 and learner.updates == 1


def test_max_bad_updates_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"learner\.max_bad_updates must be >= 1, got 0"):
        LearnerConfig(max_bad_updates=0).validate()
    assert cfgmod.load(overrides=["learner.max_bad_updates=7"]).learner.max_bad_updates == 7


def test_non_finite_weights_are_never_checkpointed(tmp_path: Path) -> None:
    newest, prev, learner = saved_twice(tmp_path)
    kept = {p: p.read_bytes() for p in (newest, prev)}
    poke(next(learner.online.parameters()), math.inf)
    with pytest.raises(CheckpointError, match=r"c\.safetensors: not written: 1 tensors hold non"):
        checkpoint.save(newest, learner, {"n": 3}, "", prev)
    assert {p: p.read_bytes() for p in tmp_path.iterdir()} == kept  # both, and no temporary


# ----------------------------------------------------------------- the prefetcher


def frames(*values: int) -> list[bytes]:
    return [compress(np.full((64, 64), v, np.uint8), "zstd") for v in values]


def sample(reward: float, top: list[bytes] | None = None, rows: int = ROWS) -> Sample:
    """``rows`` rows over 5 frames (a stack of 4 and the next), all rewards ``reward``."""
    blobs = frames(10, 20, 30, 40, 50)
    return Sample(
        ids=np.arange(rows), actions=np.zeros(rows, np.int64),
        rewards=np.full(rows, reward, np.float32), terminal=np.zeros(rows, bool),
        index=np.tile(np.arange(5), (rows, 1)), top=top or blobs, fpv=blobs,
    )  # fmt: skip


def scripted(replies: list[Sample | Exception]) -> Callable[[int], Sample]:
    """A fetch giving ``replies`` in turn (an exception is raised), then timing out."""
    lock, left = threading.Lock(), list(replies)

    def fetch(rows: int) -> Sample:
        with lock:
            reply = left.pop(0) if left else ReplayError("no reply within 0.05 s", True)
        if isinstance(reply, Exception):
            if isinstance(reply, ReplayError) and reply.timed_out:
                threading.Event().wait(0.05)
            raise reply
        return reply

    return fetch


def test_the_prefetcher_skips_bad_replies_and_fetches_on() -> None:
    garbage = [b"not a zstd frame", *frames(20, 30, 40, 50)]
    replies: list[Sample | Exception] = [
        sample(1.0, top=garbage),
        ReplayError("replay/sample: rejected (shape: too many rows)", reason="shape"),
        sample(2.0),
        RuntimeError("a bug"),  # not a bad reply: surfaced
        sample(3.0),
    ]
    bad: list[Exception] = []
    prefetch = Prefetcher(scripted(replies), ROWS, 0.99, 64, "zstd", depth=1, on_bad=bad.append)
    try:
        first = prefetch.next(timeout_s=10)
        with pytest.raises(RuntimeError, match="a bug"):
            prefetch.next(timeout_s=10)
        second = prefetch.next(timeout_s=10)
        with pytest.raises(queue.Empty):
            prefetch.next(timeout_s=0.3)
    finally:
        prefetch.close()
    assert first.rewards.tolist() == [2.0] * ROWS and second.rewards.tolist() == [3.0] * ROWS
    assert first.top[0, 0, 0, 0] == 10  # decoded frames
    assert prefetch.bad_samples == 2
    assert isinstance(bad[0], CodecError) and isinstance(bad[1], ReplayError)


# ----------------------------------------------------------------- the learner service

RUN = "faults"
OVERFLOWING = 3.0e38  # a float32 reward whose squared (or summed) TD error is infinite
KEYS = Keys(RUN)


class FakeReplay:
    """The replay's sample queryable, answering from a script: each entry is the payload of one
    reply; past the end, good samples."""

    def __init__(self, session: zenoh.Session) -> None:
        self.script: list[bytes] = []
        self.lock = threading.Lock()
        self.queryable = session.declare_queryable(KEYS.sample, self.on_query)

    def on_query(self, query: zenoh.Query) -> None:
        with self.lock:
            payload = self.script.pop(0) if self.script else encode(sample(1.0))
        with query:
            query.reply(query.key_expr, payload)


@pytest.fixture
def peer() -> Iterator[tuple[zenoh.Session, int]]:
    """A session listening on loopback that the learner connects to: the test's replay, actor
    and observer."""
    port = free_port()
    net = NetworkConfig(mode="peer", listen=f"tcp/127.0.0.1:{port}")
    with zenoh.open(session_config(net)) as s:
        yield s, port


def episode(k: int) -> EpisodeEnd:
    return EpisodeEnd(
        actor=0, episode=k, robots=1, score=1.0, success=False, collisions=0, steps=3,
        global_step=3 * k,
    )  # fmt: skip


def test_the_learner_service_skips_bad_data_and_stops_after_too_many_bad_updates(
    tmp_path: Path, peer: tuple[zenoh.Session, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    s, port = peer
    monkeypatch.setattr(keeper, "EPISODE_QUEUE", 4)
    config = cfgmod.load(
        preset="smoke",
        overrides=[
            f"run.name={RUN}", f"run.root_dir={tmp_path}",
            f"network.connect=tcp/127.0.0.1:{port}", "network.timeout_s=2",
            "learner.batch_size=8", "learner.batches_per_request=1", "learner.prefetch_depth=1",
            "learner.publish_every_updates=2", "learner.max_bad_updates=3",
            "learner.checkpoint_interval_s=1",
        ],
    )  # fmt: skip
    published: list[Weights] = []
    weights_sub = s.declare_subscriber(
        KEYS.weights, lambda m: published.append(decode(m.payload.to_bytes(), Weights))
    )
    node = learner_node.LearnerNode(config)
    failure: list[BaseException] = []

    def serve() -> None:
        try:
            node.serve()
        except BaseException as exc:  # handed to the test thread
            failure.append(exc)

    thread = threading.Thread(target=serve, name="learner")
    thread.start()
    try:
        wait_alive(s, KEYS.alive("learner"), 60)  # its subscriber is declared

        # no replay yet: the loop drains the bounded episode queue twice a second, so a burst
        # overflows it; what does not fit is dropped and counted with the invalid message
        pub = s.declare_publisher(
            KEYS.telemetry_episodes, congestion_control=zenoh.CongestionControl.BLOCK
        )
        pub.put(b"\xc1 not msgpack")
        for k in range(40):
            pub.put(encode(episode(k)))

        def all_accounted() -> bool:
            st = status_of(s, KEYS.status("learner"), LearnerStatus)
            return st is not None and st.episodes + st.rejected.get("telemetry/episodes", 0) == 41

        wait_for(all_accounted, 30, "not every episode message was written or refused")
        st = status_of(s, KEYS.status("learner"), LearnerStatus)
        assert st is not None and 1 <= st.episodes <= 36  # the queue holds 4 at a time
        assert st.rejected["telemetry/episodes"] >= 5

        # a replay that sends garbage, a frame that does not decompress, and a reward that is
        # finite on the wire (NaN is refused there) but overflows the loss
        replay = FakeReplay(s)
        garbage_frame = [b"not a zstd frame", *frames(20, 30, 40, 50)]
        with replay.lock:
            replay.script = [b"\x93garbage", encode(sample(1.0, top=garbage_frame))]
            replay.script.append(encode(sample(OVERFLOWING)))

        def trained() -> bool:
            st = status_of(s, KEYS.status("learner"), LearnerStatus)
            return st is not None and st.updates >= 6 and st.skipped_updates == 1

        wait_for(trained, 90, "the learner did not train on past the bad replies")
        st = status_of(s, KEYS.status("learner"), LearnerStatus)
        assert st is not None and st.bad_samples == 2 and st.skipped_updates == 1
        assert math.isfinite(st.loss)
        wait_for(RunPaths(tmp_path / RUN).checkpoint.exists, 30, "no checkpoint")

        # only overflowing rewards from now on: max_bad_updates skipped in a row stop the learner
        with replay.lock:
            replay.script = [encode(sample(OVERFLOWING)) for _ in range(50)]
        thread.join(timeout=60)
        assert not thread.is_alive()
    finally:
        node.request_stop()
        thread.join(timeout=60)
        del weights_sub
    assert len(failure) == 1 and isinstance(failure[0], BadUpdatesError), failure
    message = str(failure[0])
    path = RunPaths(tmp_path / RUN).checkpoint
    assert "learner.max_bad_updates = 3" in message and f"{path}, is kept" in message
    print(message, file=sys.stderr)
    saved = checkpoint.read_info(path).counters
    assert saved["updates"] <= node.learner.updates and node.learner.bad_streak == 3
    # every publication holds other weights: a skipped update publishes nothing
    updates = [w.update for w in published]
    assert len(updates) >= 3 and len(set(updates)) == len(updates)
    assert all(u % 2 == 0 for u in updates)
    rows = (tmp_path / RUN / "episodes.jsonl").read_text().splitlines()
    assert len(rows) == st.episodes


# ----------------------------------------------------------------- the local trainer


def test_the_local_trainer_skips_the_same_way_and_stops_without_a_checkpoint(
    tmp_path: Path,
) -> None:
    from services.local import Trainer

    overrides = [
        f"run.root_dir={tmp_path}", "replay.sampler=prioritized",
        "replay.min_size_transitions=20", "learner.batch_size=8", "learner.max_bad_updates=4",
        "learner.updates_per_env_step=1", "learner.checkpoint_interval_s=1000",
    ]  # fmt: skip
    trainer = Trainer(cfgmod.load(preset="smoke", overrides=overrides), fresh=True)
    poke(next(trainer.learner.online.parameters()), math.nan)  # every update is non-finite
    with pytest.raises(BadUpdatesError, match=r"learner\.max_bad_updates = 4.*none was written"):
        trainer.run(max_env_steps=200)
    assert trainer.learner.skipped_updates == 4 and trainer.learner.updates == 0
    assert not trainer.record.paths.checkpoint.exists()  # nothing written, not even at the end
    # no NaN TD error became a priority: every leaf still holds the insert value
    assert isinstance(trainer.sampler, PrioritizedSampler)
    leaves = trainer.sampler.tree.get(np.arange(trainer.store.size))
    assert np.isfinite(leaves).all() and len(set(leaves.tolist())) == 1
