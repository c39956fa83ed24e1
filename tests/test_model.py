"""The five networks of docs/paper.md §4: shapes layer by layer, the dueling join, parameters."""

from __future__ import annotations

import copy
import math

import pytest
import safetensors.torch
import torch

from common.model import (
    VARIANTS,
    MaxPool2x2,
    QNetwork,
    build_network,
    dueling_combine,
    fpv_stream,
    load_weights,
    scaled,
    to_bf16,
    top_stream,
    weights_to_bytes,
)


def frames(batch: int = 2, value: int | None = None, seed: int = 0) -> torch.Tensor:
    if value is not None:
        return torch.full((batch, 4, 64, 64), value, dtype=torch.uint8)
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 4, 64, 64), dtype=torch.uint8, generator=g)


def shapes(stream: torch.nn.Sequential, x: torch.Tensor) -> list[tuple[int, ...]]:
    out = []
    for layer in stream:
        x = layer(x)
        if not isinstance(layer, torch.nn.ReLU):
            out.append(tuple(x.shape[1:]))
    return out


def test_top_stream_shapes() -> None:
    got = shapes(top_stream(), frames().float())
    assert got == [(64, 30, 30), (64, 15, 15), (128, 7, 7), (256, 3, 3), (128, 1, 1), (128,)]


def test_first_person_stream_shapes() -> None:
    got = shapes(fpv_stream(), frames().float())
    assert got == [(64, 30, 30), (64, 15, 15), (128, 7, 7), (64, 3, 3), (576,)]


def test_pool_then_relu_is_the_papers_relu_then_pool_value_and_gradient() -> None:
    """The first block is Conv -> MaxPool -> ReLU: the paper's ReLU -> MaxPool swapped, the
    same values and the same gradients (ReLU is monotone; both send a window's gradient to its
    largest input, or nowhere when that is not positive)."""
    for stream in (top_stream(), fpv_stream()):
        conv = stream[0]
        assert isinstance(conv, torch.nn.Conv2d)
        assert isinstance(stream[1], torch.nn.MaxPool2d) and isinstance(stream[2], torch.nn.ReLU)
        paper = torch.nn.Sequential(conv, torch.nn.ReLU(), torch.nn.MaxPool2d(2))
        x = frames(4).float() / 255.0
        grads = []
        for block in (paper, stream[:3]):
            conv.zero_grad()
            out: torch.Tensor = block(x)
            (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()  # type: ignore[no-untyped-call]
            assert conv.weight.grad is not None
            grads.append((out.detach().clone(), conv.weight.grad.clone()))
        assert torch.equal(grads[0][0], grads[1][0])
        assert torch.equal(grads[0][1], grads[1][1])


@pytest.mark.parametrize("size", [(30, 30), (15, 15), (7, 8)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_no_grad_pooling_is_max_pool_2d(size: tuple[int, int], dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 5, *size, generator=g).round(decimals=1).to(dtype)  # ties included
    pool = MaxPool2x2()
    for layout in (torch.contiguous_format, torch.channels_last):
        y = x.contiguous(memory_format=layout)
        with torch.no_grad():
            assert torch.equal(pool(y), torch.nn.functional.max_pool2d(y, 2))
    leaf = x.clone().requires_grad_(True)  # with a gradient: PyTorch's own kernel and backward
    pool(leaf).sum().backward()
    ref = x.clone().requires_grad_(True)
    torch.nn.functional.max_pool2d(ref, 2).sum().backward()  # type: ignore[no-untyped-call]
    assert leaf.grad is not None and ref.grad is not None and torch.equal(leaf.grad, ref.grad)


def test_frames_scaled_under_bf16_autocast_are_the_float32_quotient_cast() -> None:
    every = torch.arange(256, dtype=torch.uint8).view(1, 1, 16, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = scaled(every)
    assert got.dtype == torch.bfloat16
    assert torch.equal(got, (every.float() / 255.0).to(torch.bfloat16))
    assert torch.equal(scaled(every), every.float() / 255.0)  # float32 outside autocast


def test_scaling_leaves_the_callers_tensor_alone() -> None:
    x = frames(2).float()
    before = x.clone()
    net = build_network("tfdueling", channels_last=False)
    with torch.no_grad():
        net(x, x)
    assert torch.equal(x, before)


@pytest.mark.parametrize(
    "variant,features",
    [("tfdueling", 704), ("tfddqn", 704), ("tfdqn", 704), ("tdueling", 128), ("fdueling", 576)],
)
def test_joined_features_and_q_shape(variant: str, features: int) -> None:
    net = build_network(variant)
    assert net.features(frames(), frames(seed=1)).shape == (2, features)
    q = net(frames(), frames(seed=1))
    assert q.shape == (2, 3) and q.dtype == torch.float32


def test_variant_table_is_the_paper() -> None:
    assert {k: (v.top, v.fpv, v.dueling, v.double_q) for k, v in VARIANTS.items()} == {
        "tfdueling": (True, True, True, True),
        "tfddqn": (True, True, False, True),
        "tfdqn": (True, True, False, False),
        "tdueling": (True, False, True, True),
        "fdueling": (False, True, True, True),
    }


def test_one_stream_variants_ignore_the_other_input() -> None:
    top, fpv, other = frames(), frames(seed=1), frames(seed=2)
    t, f, tf = build_network("tdueling"), build_network("fdueling"), build_network("tfdueling")
    with torch.no_grad():
        assert torch.equal(t(top, fpv), t(top, other))
        assert torch.equal(f(top, fpv), f(other, fpv))
        assert not torch.equal(tf(top, fpv), tf(top, other))
        assert not torch.equal(tf(top, fpv), tf(other, fpv))


def test_dueling_combine_by_hand() -> None:
    v = torch.tensor([[1.0], [-2.0]])
    a = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 3.0]])
    assert dueling_combine(v, a).tolist() == [[0.0, 1.0, 2.0], [-3.0, -3.0, 0.0]]


def test_parameter_count_of_tfdueling() -> None:
    # top 670,528 + first-person 154,112 + value 361,473 + advantage 362,499 (counted by hand)
    assert sum(p.numel() for p in QNetwork("tfdueling").parameters()) == 1_548_612


def test_inputs_are_scaled_to_unit_range() -> None:
    net = build_network("tdueling")
    assert net.top is not None
    with torch.no_grad():
        expected = net.top(torch.ones(1, 4, 64, 64))
        assert torch.allclose(net.features(frames(1, 255), frames(1, 0)), expected)


def test_unknown_variant() -> None:
    with pytest.raises(ValueError, match="unknown variant 'dueling'"):
        build_network("dueling")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_loaded_weights_with_one_non_finite_value_are_refused_and_the_net_unchanged(
    bad: float,
) -> None:
    net, source = build_network("tdueling"), build_network("tdueling")
    state = {
        k: v.clone(memory_format=torch.contiguous_format) for k, v in source.state_dict().items()
    }
    state["head.value.0.weight"].view(-1)[7] = bad
    before = {k: v.clone() for k, v in net.state_dict().items()}
    with pytest.raises(ValueError, match=r"head\.value\.0\.weight: holds NaN or infinite"):
        load_weights(net, safetensors.torch.save(state))
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())


def test_loaded_weights_whose_sum_overflows_but_every_value_is_finite_are_taken() -> None:
    net, source = build_network("tdueling"), build_network("tdueling")
    state = {
        k: v.clone(memory_format=torch.contiguous_format) for k, v in source.state_dict().items()
    }
    state["head.value.0.weight"].fill_(3e38)  # each finite, their float32 sum infinite
    load_weights(net, safetensors.torch.save(state))
    assert torch.equal(net.state_dict()["head.value.0.weight"], state["head.value.0.weight"])


@pytest.mark.parametrize("variant", VARIANTS)
def test_bf16_weights_give_a_bf16_forward_the_very_q_values_of_float32_ones(variant: str) -> None:
    """An actor acting in bf16 takes the learner's bfloat16 publication: under bf16 autocast
    every weight is rounded to bf16 before use, so the Q-values are equal, bit for bit."""
    full, half = build_network(variant).eval(), build_network(variant).eval()
    load_weights(half, weights_to_bytes(full, torch.bfloat16), bf16=True)
    pairs = zip(full.parameters(), half.parameters(), strict=True)
    assert not all(torch.equal(a, b) for a, b in pairs)  # rounded
    top, fpv = frames(8, seed=1), frames(8, seed=2)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        q_full, q_half = full(top, fpv), half(top, fpv)
    assert q_full.dtype == torch.bfloat16 and torch.equal(q_full, q_half)
    with torch.no_grad():  # in float32 they differ: a float32 actor takes float32 weights
        assert not torch.equal(full(top, fpv), half(top, fpv))


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_network_kept_in_bf16_gives_the_q_values_of_float32_under_autocast(variant: str) -> None:
    """A bf16 actor keeps its network in bf16 (``to_bf16``), so no forward casts the weights
    again: under bf16 autocast its Q-values are those of the float32 network, bit for bit,
    whether it was converted or took the learner's float32 or bfloat16 publication."""
    full = build_network(variant).eval()
    converted = to_bf16(copy.deepcopy(full))
    loaded = [to_bf16(build_network(variant).eval()) for _ in range(2)]
    load_weights(loaded[0], weights_to_bytes(full), bf16=True)  # float32, rounded on load
    load_weights(loaded[1], weights_to_bytes(full, torch.bfloat16), bf16=True)
    assert all(p.dtype == torch.bfloat16 for p in converted.parameters())
    top, fpv = frames(8, seed=3), frames(8, seed=4)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        expected = full(top, fpv)
        for net in (converted, *loaded):
            assert torch.equal(net(top, fpv), expected)


def test_bf16_weights_are_refused_where_the_forward_is_float32() -> None:
    net, source = build_network("tdueling"), build_network("tdueling")
    before = {k: v.clone() for k, v in net.state_dict().items()}
    with pytest.raises(ValueError, match=r"dtype torch\.bfloat16, expected torch\.float32$"):
        load_weights(net, weights_to_bytes(source, torch.bfloat16))
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    half = safetensors.torch.load(weights_to_bytes(source, torch.float16))
    with pytest.raises(ValueError, match="float16, expected torch.float32 or torch.bfloat16"):
        load_weights(net, safetensors.torch.save(half), bf16=True)
