"""The learner's update, target sync and checkpoints (safetensors, no pickle)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.learner_bench import resident_batch
from common.config import LearnerConfig
from services.actor.rollout import Policy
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


def test_q_values_for_acting() -> None:
    learner = Learner(CFG)
    stacks = np.zeros((3, 4, 64, 64), dtype=np.uint8)
    q = Policy(learner.online, np.random.default_rng(0), CFG.precision).q_values(stacks, stacks)
    assert q.shape == (3, 3) and q.dtype == np.float32
