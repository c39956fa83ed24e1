"""The learner's update, target sync and checkpoints (safetensors, no pickle)."""

from __future__ import annotations

import dataclasses
import os
import stat
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from bench.learner_bench import resident_batch
from common.config import LearnerConfig
from services.actor.policy import Policy
from services.learner import checkpoint
from services.learner.checkpoint import CheckpointError
from services.learner.update import Learner

CFG = LearnerConfig(learning_rate=1e-3, target_sync_updates=3)


def params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_target_syncs_every_c_updates() -> None:
    learner = Learner(CFG)
    batch = resident_batch(8)
    assert same(params(learner.online), params(learner.target))
    learner.update(batch)
    learner.update(batch)
    assert not same(params(learner.online), params(learner.target))
    learner.update(batch)  # the third update copies
    assert same(params(learner.online), params(learner.target))
    assert learner.updates == 3


def test_updates_fit_a_fixed_batch() -> None:
    learner = Learner(dataclasses.replace(CFG, target_sync_updates=1000))
    batch = resident_batch(8)
    first = learner.update(batch).loss
    for _ in range(15):
        last = learner.update(batch)
    assert last.loss < first * 0.5
    assert last.td_error.shape == (8,)


def test_checkpoint_round_trip_resumes_exactly(tmp_path: Path) -> None:
    path = tmp_path / "ckpt.safetensors"
    a = Learner(CFG)
    batch = resident_batch(4)
    for _ in range(2):
        a.update(batch)
    checkpoint.save(path, a, {"global_step": 17}, "[run]\n")
    b = Learner(dataclasses.replace(CFG, seed=99))
    counters = checkpoint.load(path, b)
    assert counters["global_step"] == 17 and b.updates == 2
    assert same(params(a.online), params(b.online)) and same(params(a.target), params(b.target))
    a.update(batch)
    b.update(batch)  # Adam's moments came back too: the next step is identical
    assert same(params(a.online), params(b.online))
    assert path.read_bytes()[8:9] == b"{"  # a safetensors header, not a pickle


def test_a_checkpoint_of_the_other_adam_kernel_resumes_exactly_on_this_ones(
    tmp_path: Path,
) -> None:
    """A checkpoint written with Adam's multi-tensor kernel (as before fused Adam, or on a
    build without it) resumes with the same next step, and the learner keeps its own kernel."""
    path = tmp_path / "ckpt.safetensors"
    a = Learner(CFG)
    a.optimizer = torch.optim.Adam(list(a.online.parameters()), lr=CFG.learning_rate)
    batch = resident_batch(4)
    a.update(batch)
    checkpoint.save(path, a, {}, "")
    b = Learner(CFG)
    fused = b.optimizer.param_groups[0]["fused"]
    checkpoint.load(path, b)
    assert b.optimizer.param_groups[0]["fused"] == fused and fused  # this build has it on CPU
    a.update(batch)
    b.update(batch)
    for x, y in zip(params(a.online), params(b.online), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-7)


def test_unreadable_and_mismatched_checkpoints(tmp_path: Path) -> None:
    learner = Learner(CFG)
    good = tmp_path / "good.safetensors"
    checkpoint.save(good, learner, {}, "")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x80\x04not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"junk\.safetensors: not a readable checkpoint"):
        checkpoint.load(junk, learner)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=r"cut\.safetensors"):
        checkpoint.load(cut, learner)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        checkpoint.load(tmp_path / "missing.safetensors", learner)
    other = Learner(dataclasses.replace(CFG, variant="tdueling"))
    with pytest.raises(CheckpointError, match=r"variant 'tfdueling', the learner is 'tdueling'"):
        checkpoint.load(good, other)


def saved_twice(tmp_path: Path) -> tuple[Path, Path, Learner]:
    """A checkpoint at update 1 (``{"n": 1}``) moved aside by one at update 2 (``{"n": 2}``)."""
    newest, prev = tmp_path / "c.safetensors", tmp_path / "c.prev.safetensors"
    learner, batch = Learner(CFG), resident_batch(4)
    for n in (1, 2):
        learner.update(batch)
        checkpoint.save(newest, learner, {"n": n}, "", prev)
    return newest, prev, learner


def test_the_previous_checkpoint_is_kept_and_a_cut_write_leaves_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    newest, prev, learner = saved_twice(tmp_path)
    assert checkpoint.read_info(newest).counters == {"n": 2, "updates": 2}
    assert checkpoint.read_info(prev).counters == {"n": 1, "updates": 1}
    assert set(tmp_path.iterdir()) == {newest, prev}  # no temporary file left
    synced: list[int] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.fstat(fd).st_mode)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    checkpoint.save(newest, learner, {"n": 2}, "", prev)
    assert [stat.S_ISDIR(mode) for mode in synced] == [False, True]  # the file, then its folder

    def no_disk(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_disk)  # killed while the new file is written
    with pytest.raises(OSError, match="No space"):
        checkpoint.save(newest, learner, {"n": 3}, "", prev)
    monkeypatch.undo()
    assert set(tmp_path.iterdir()) == {newest, prev}
    assert checkpoint.read_info(newest).counters["n"] == 2
    assert checkpoint.read_info(prev).counters["n"] == 2  # from the save that counted fsyncs

    renames: list[Path] = []
    real_replace = os.replace

    def cut_after_one(src: Path, dst: Path) -> None:
        renames.append(Path(dst))
        if len(renames) == 2:
            raise OSError("killed between the renames")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", cut_after_one)
    with pytest.raises(OSError, match="between"):
        checkpoint.save(newest, learner, {"n": 3}, "", prev)
    monkeypatch.undo()
    assert renames == [prev, newest] and not newest.exists()
    resumed = checkpoint.resume([newest, prev], Learner(CFG))
    assert resumed is not None and resumed.path == prev and resumed.counters["n"] == 2


def test_a_damaged_newest_checkpoint_falls_back_to_the_previous(tmp_path: Path) -> None:
    newest, prev, _ = saved_twice(tmp_path)
    raw = bytearray(newest.read_bytes())
    raw[-3] ^= 0x01  # one flipped bit in the tensors: safetensors alone would not notice
    newest.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"c\.safetensors: damaged"):
        checkpoint.load(newest, Learner(CFG))
    other = Learner(CFG)
    resumed = checkpoint.resume([newest, prev], other)
    assert resumed is not None and resumed.path == prev and resumed.counters["n"] == 1
    assert other.updates == 1 and len(resumed.skipped) == 1 and "damaged" in resumed.skipped[0]
    checkpoint.save(newest, other, {"n": 4}, "", prev)  # the damaged one is not kept as prev
    assert checkpoint.read_info(prev).counters["n"] == 1
    newest.write_bytes(newest.read_bytes()[:5000])  # cut short
    resumed = checkpoint.resume([newest, prev], Learner(CFG))
    assert resumed is not None and resumed.path == prev
    prev.write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="no usable checkpoint"):
        checkpoint.resume([newest, prev], Learner(CFG))
    assert checkpoint.resume([tmp_path / "none", tmp_path / "nor"], Learner(CFG)) is None


def test_a_checkpoint_of_format_version_1_still_loads(tmp_path: Path) -> None:
    path = tmp_path / "v2.safetensors"
    learner = Learner(CFG)
    learner.update(resident_batch(4))
    checkpoint.save(path, learner, {"episodes": 3}, "")
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    del metadata["sha256"]
    old = tmp_path / "v1.safetensors"  # as written before the digest
    save_file(load_file(str(path)), str(old), metadata={**metadata, "version": "1"})
    resumed = checkpoint.resume([old], Learner(CFG))
    assert resumed is not None and resumed.counters == {"episodes": 3, "updates": 1}


def test_q_values_for_acting() -> None:
    learner = Learner(CFG)
    stacks = np.zeros((3, 4, 64, 64), dtype=np.uint8)
    q = Policy(learner.online, np.random.default_rng(0), CFG.precision).q_values(stacks, stacks)
    assert q.shape == (3, 3) and q.dtype == np.float32
