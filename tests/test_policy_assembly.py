"""One place assembles the policy (services/actor/policy.py) for the actor, the local trainer and
the evaluator; the actor's forward batches are known before its rollouts exist."""

from __future__ import annotations

import numpy as np
import torch

from common.model import build_network
from services.actor.policy import SwappedNetwork, assemble_policy, eager_forward
from services.actor.vector import forward_batches


def test_an_actors_policy_acts_on_a_swapped_pair_kept_in_bf16() -> None:
    net = build_network("tfdueling").eval()
    ready = assemble_policy(net, np.random.default_rng(0), {2}, "bf16", swapped=True)
    assert isinstance(ready.nets, SwappedNetwork)
    assert ready.precision.precision == "bf16" and ready.compiled.precision == "eager"
    assert all(p.dtype == torch.bfloat16 for p in ready.nets.current.parameters())
    assert ready.policy.forward is eager_forward and ready.policy.precision == "bf16"
    frames = np.zeros((2, 4, 64, 64), dtype=np.uint8)
    assert ready.policy.q_values(frames, frames).shape == (2, 3)


def test_the_trainer_and_evaluator_act_on_the_network_they_hold() -> None:
    net = build_network("tfdueling").eval()
    ready = assemble_policy(net, np.random.default_rng(0), {1})
    assert ready.nets is None and ready.policy.net is net and ready.precision.precision == "fp32"


def test_auto_precision_times_the_candidates_and_names_its_choice() -> None:
    net = build_network("tfdueling").eval()
    ready = assemble_policy(net, np.random.default_rng(0), {1}, "auto", swapped=True)
    assert ready.precision.precision in ("fp32", "bf16")
    assert ready.precision.describe()


def test_forward_batches_follow_the_overlap_groups() -> None:
    assert forward_batches(1, 2, overlap=True) == {2}
    assert forward_batches(8, 2, overlap=False) == {16}
    assert forward_batches(8, 2, overlap=True) == {8}
    assert forward_batches(5, 1, overlap=True) == {3, 2}
