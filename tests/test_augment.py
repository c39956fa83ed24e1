"""The knobs of data-efficient learning in the learner's update: random shifts of the training
frames (one offset per row and stream, the same across a stack, s and s' independent, never when
acting), the soft target's arithmetic and shrink-and-perturb resets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch alias

from common import config as cfgmod
from common.config import ConfigError
from common.model import build_network
from services.actor.policy import Policy
from services.learner import augment
from services.learner.update import Learner, shrink_perturb, synthetic_batch

PAD = 4
SMALL = ["learner.precision=fp32", "learner.variant=tdueling"]  # one stream: cheaper updates


def frames(rows: int = 16, seed: int = 0) -> torch.Tensor:
    """Stacks whose every pixel is distinct: a moved pixel cannot pass for another."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (rows, 4, 64, 64), dtype=torch.uint8, generator=g)


OFFSETS = torch.tensor([(dy, dx) for dy in range(-PAD, PAD + 1) for dx in range(-PAD, PAD + 1)])


def offset_of(before: torch.Tensor, after: torch.Tensor) -> tuple[int, int]:
    """The one (dy, dx) that maps the frame ``before`` [H, W] to ``after`` by :func:`shift`."""
    every = augment.shift(before.expand(len(OFFSETS), 1, *before.shape), OFFSETS)[:, 0]
    found = (every == after).flatten(1).all(dim=1).nonzero().flatten().tolist()
    assert len(found) == 1, found
    dy, dx = OFFSETS[found[0]].tolist()
    return dy, dx


def test_shift_is_pad_with_edge_pixels_then_crop() -> None:
    x = frames(8)
    offsets = torch.tensor([[-4, 4], [0, 0], [3, -2], [4, 4], [-1, 0], [2, 1], [0, -4], [1, 1]])
    padded = F.pad(x.float(), (PAD, PAD, PAD, PAD), mode="replicate")
    for b, (dy, dx) in enumerate(offsets.tolist()):
        crop = padded[b, :, PAD + dy : PAD + dy + 64, PAD + dx : PAD + dx + 64]
        assert torch.equal(augment.shift(x, offsets)[b], crop.to(torch.uint8))
    assert torch.equal(augment.shift(x, torch.zeros(8, 2, dtype=torch.int64)), x)


def test_one_offset_per_row_for_its_whole_stack_and_different_across_rows() -> None:
    x = frames(12)
    out = augment.random_shift(x, PAD, torch.Generator().manual_seed(1))
    assert out.shape == x.shape and out.dtype == torch.uint8
    seen = set()
    for b in range(len(x)):
        first = offset_of(x[b, 0], out[b, 0])
        assert all(offset_of(x[b, k], out[b, k]) == first for k in range(1, 4))  # one per stack
        seen.add(first)
    assert len(seen) >= 8  # 81 possible offsets, 12 rows: rows differ


def test_the_update_shifts_s_and_s_next_and_both_streams_independently() -> None:
    cfg = cfgmod.load("smoke", overrides=["learner.augment=shift", "learner.precision=fp32"])
    learner = Learner(cfg.learner)
    seen: list[torch.Tensor] = []
    original = learner.online.forward

    def spy(top: torch.Tensor, fpv: torch.Tensor) -> torch.Tensor:
        seen.extend((top.clone(), fpv.clone()))
        return original(top, fpv)

    learner.online.forward = spy  # type: ignore[method-assign]
    x = frames(8)
    batch = dataclasses.replace(synthetic_batch(8), top=x, fpv=x, next_top=x, next_fpv=x)
    learner.update(batch)
    top, fpv, next_top, next_fpv = seen[:4]  # q(s), then the online net on s' (double DQN)
    for b in range(8):
        shifts = [offset_of(x[b, 0], t[b, 0]) for t in (top, fpv, next_top, next_fpv)]
        assert len(set(shifts)) > 1 or shifts[0] == (0, 0)  # one offset each, drawn apart
    differs = sum(offset_of(x[b, 0], top[b, 0]) != offset_of(x[b, 0], next_top[b, 0])
                  for b in range(8))  # fmt: skip
    assert differs >= 6  # s and s' each get their own offsets


def test_no_shift_when_acting_or_when_off() -> None:
    cfg = cfgmod.load("smoke", overrides=["learner.augment=shift", "learner.precision=fp32"])
    learner = Learner(cfg.learner)
    x = frames(3).numpy()
    q = Policy(learner.online.eval(), np.random.default_rng(0)).q_values(x, x)
    with torch.no_grad():
        raw = learner.online(torch.from_numpy(x), torch.from_numpy(x)).numpy()
    np.testing.assert_array_equal(q, raw)  # the policy sees the frames as rendered
    off = Learner(dataclasses.replace(cfg.learner, augment="off"))
    batch = synthetic_batch(4)
    assert off._augment(batch.top) is batch.top


def test_soft_target_moves_tau_of_the_way_after_every_update() -> None:
    tau = 0.1
    cfg = cfgmod.load(
        "smoke", overrides=[f"learner.target_tau={tau}", "learner.target_sync_updates=1", *SMALL],
    )  # fmt: skip
    learner = Learner(cfg.learner)
    with torch.no_grad():  # a target apart from the online net, so the average shows
        for p in learner.target.parameters():
            p.mul_(0.5)
    before = [p.clone() for p in learner.target.parameters()]
    learner.update(synthetic_batch(8))
    for old, new, online in zip(
        before, learner.target.parameters(), learner.online.parameters(), strict=True
    ):
        torch.testing.assert_close(new, old + tau * (online - old), rtol=1e-6, atol=1e-7)
    assert not torch.equal(next(learner.target.parameters()), next(learner.online.parameters()))


def test_hard_copy_every_c_updates_without_tau() -> None:
    cfg = cfgmod.load("smoke", overrides=["learner.target_sync_updates=2", *SMALL])
    learner = Learner(cfg.learner)
    start = [p.clone() for p in learner.target.parameters()]
    learner.update(synthetic_batch(8))
    assert all(torch.equal(a, b) for a, b in zip(start, learner.target.parameters(), strict=True))
    learner.update(synthetic_batch(8, seed=1))
    for t, o in zip(learner.target.parameters(), learner.online.parameters(), strict=True):
        assert torch.equal(t, o)


def test_shrink_and_perturb_mixes_in_a_fresh_initialisation() -> None:
    net, fresh = build_network("tdueling"), build_network("tdueling")
    before = [p.clone() for p in net.parameters()]
    shrink_perturb(net, fresh, 0.8)
    for old, new, f in zip(before, net.parameters(), fresh.parameters(), strict=True):
        torch.testing.assert_close(new, 0.8 * old + 0.2 * f)
    base = [*SMALL, "learner.target_sync_updates=1000"]
    resets = ["learner.reset_every_updates=2", "learner.reset_shrink=0.5"]
    learner = Learner(cfgmod.load("smoke", overrides=[*base, *resets]).learner)
    plain = Learner(cfgmod.load("smoke", overrides=base).learner)  # the same steps, no reset
    for k in range(2):
        batch = synthetic_batch(8, seed=k)
        learner.update(batch)
        plain.update(batch)
    with torch.random.fork_rng():
        torch.manual_seed(0 + 2)  # a reset's draw: the learner's seed plus its update count
        drawn = build_network("tdueling")
    for got, trained, f in zip(
        learner.online.parameters(), plain.online.parameters(), drawn.parameters(), strict=True
    ):
        torch.testing.assert_close(got, 0.5 * trained + 0.5 * f)


@pytest.mark.parametrize(
    "item", ["learner.target_tau=1.5", "learner.augment_pad_px=0", "learner.reset_shrink=-0.1",
             "learner.augment=crop", "learner.reset_every_updates=-1"],
)  # fmt: skip
def test_bad_knob_values_name_the_key(item: str) -> None:
    with pytest.raises(ConfigError, match=item.split("=", maxsplit=1)[0].replace(".", r"\.")):
        cfgmod.load("smoke", overrides=[item])
