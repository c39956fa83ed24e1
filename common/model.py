"""The networks of docs/paper.md §4 (paper §5.1, Fig. 5, eq. 4).

Inputs are uint8 stacks ``[B, 4, 64, 64]`` scaled to [0, 1]; every convolution is unpadded with a
ReLU after it. The top stream ends in 128 features, the first-person stream in 576, the dueling
stream joins them (704) and computes ``Q = V + (A - mean(A))``. A one-stream variant ignores the
other input.

Example::

    net = build_network("tfdueling")
    q = net(top, fpv)          # [B, 3] float32
    net.spec.double_q          # True: train it with the double-DQN target (eq. 5)

The first block of each stream is written Conv -> MaxPool -> ReLU, the paper's Conv -> ReLU ->
MaxPool with the two swapped: ReLU is monotone, so ``max(relu(x)) == relu(max(x))`` value for value
and gradient for gradient, and the ReLU then runs on a quarter of the values. Without a gradient
that MaxPool is :class:`MaxPool2x2`'s max of four strided quarters. ReLUs work in place.
Neither layer holds parameters, so checkpoints and weights are unchanged by it.

On CPU the model and its inputs use ``torch.channels_last``, which wins there (``tfd bench learner``
measures both layouts); :meth:`QNetwork.prepare` moves inputs to the network's device and layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import safetensors.torch
import torch
from torch import nn

from common.framestack import FRAME_STACK

Variant = Literal["tfdueling", "tfddqn", "tfdqn", "tdueling", "fdueling"]
NUM_ACTIONS = 3
TOP_FEATURES = 128
FPV_FEATURES = 576
HIDDEN = 512


@dataclass(frozen=True)
class VariantSpec:
    """What distinguishes the five variants the paper compares."""

    top: bool  # uses the top-view stream
    fpv: bool  # uses the first-person stream
    dueling: bool  # dueling head, else a single FC 512 -> 3 head
    double_q: bool  # double-DQN target (eq. 3/5), else DQN with a target network (eq. 2)


VARIANTS: dict[str, VariantSpec] = {
    "tfdueling": VariantSpec(top=True, fpv=True, dueling=True, double_q=True),
    "tfddqn": VariantSpec(top=True, fpv=True, dueling=False, double_q=True),
    "tfdqn": VariantSpec(top=True, fpv=True, dueling=False, double_q=False),
    "tdueling": VariantSpec(top=True, fpv=False, dueling=True, double_q=True),
    "fdueling": VariantSpec(top=False, fpv=True, dueling=True, double_q=True),
}


def scaled(frames: torch.Tensor) -> torch.Tensor:
    """Frames in [0, 1], ``frames / 255``, divided in place in a new tensor (the caller's is
    untouched). Under bf16 autocast, uint8 frames go straight to bf16: every 0..255 is exact
    there and PyTorch divides bf16 in float32, so the values are those of the float32 quotient
    cast to bf16, which the first convolution would otherwise make, without the float32 copy."""
    dtype = torch.float32
    kind = frames.device.type
    if frames.dtype == torch.uint8 and torch.is_autocast_enabled(kind):
        dtype = torch.get_autocast_dtype(kind)
    return frames.to(dtype, copy=True).div_(255.0)


class MaxPool2x2(nn.MaxPool2d):
    """``MaxPool2d(2)``. Where no gradient is wanted (the target net, the double-DQN argmax, an
    actor's forward) it takes the max of the four strided quarters instead: the same values,
    at about half the cost of a whole no-grad forward on CPU, where PyTorch's pooling kernel
    also computes the indices a backward would need (measured: a batch-32 bf16 forward of
    tfdueling 8.5-10 ms with the pooling kernel, 4.4 ms with this). With a gradient it is the
    pooling kernel itself, so training's gradients are PyTorch's."""

    def __init__(self) -> None:
        super().__init__(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            out: torch.Tensor = super().forward(x)
            return out
        h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2  # floor, as MaxPool2d does
        rows = torch.maximum(x[..., 0:h:2, :w], x[..., 1:h:2, :w])
        return torch.maximum(rows[..., 0::2], rows[..., 1::2])


def top_stream(frame_stack: int = FRAME_STACK) -> nn.Sequential:
    """64 -> 30 -> 15 -> 7 -> 3 -> 1: 128 features."""
    return nn.Sequential(
        nn.Conv2d(frame_stack, 64, 5, stride=2), MaxPool2x2(), nn.ReLU(inplace=True),
        nn.Conv2d(64, 128, 3, stride=2), nn.ReLU(inplace=True),
        nn.Conv2d(128, 256, 3, stride=2), nn.ReLU(inplace=True),
        nn.Conv2d(256, 128, 3, stride=2), nn.ReLU(inplace=True),
        nn.Flatten(),
    )  # fmt: skip


def fpv_stream(frame_stack: int = FRAME_STACK) -> nn.Sequential:
    """64 -> 30 -> 15 -> 7 -> 3, 64 channels: 576 features."""
    return nn.Sequential(
        nn.Conv2d(frame_stack, 64, 5, stride=2), MaxPool2x2(), nn.ReLU(inplace=True),
        nn.Conv2d(64, 128, 3, stride=2), nn.ReLU(inplace=True),
        nn.Conv2d(128, 64, 3, stride=2), nn.ReLU(inplace=True),
        nn.Flatten(),
    )  # fmt: skip


class DuelingHead(nn.Module):
    """Value FC 512 -> 1 and advantage FC 512 -> 3, joined as ``V + (A - mean(A))`` (eq. 4)."""

    def __init__(self, features: int, actions: int = NUM_ACTIONS) -> None:
        super().__init__()
        self.value = nn.Sequential(nn.Linear(features, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, 1))
        self.advantage = nn.Sequential(
            nn.Linear(features, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, actions)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.value(x)  # [B, 1]
        a = self.advantage(x)  # [B, A]
        return dueling_combine(v, a)


def dueling_combine(value: torch.Tensor, advantage: torch.Tensor) -> torch.Tensor:
    """``Q = V + (A - mean_a A)``: ``[B, 1]`` and ``[B, A]`` -> ``[B, A]``."""
    return value + advantage - advantage.mean(dim=1, keepdim=True)


class SingleHead(nn.Module):
    """FC 512 -> 3: the head of TFDQN and TFDDQN."""

    def __init__(self, features: int, actions: int = NUM_ACTIONS) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(features, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, actions))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(x)
        return out


class QNetwork(nn.Module):
    """One of the five variants; ``forward(top, fpv)`` -> Q values ``[B, 3]``."""

    def __init__(self, variant: str, frame_stack: int = FRAME_STACK) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
        self.variant = variant
        self.spec = VARIANTS[variant]
        self.top = top_stream(frame_stack) if self.spec.top else None
        self.fpv = fpv_stream(frame_stack) if self.spec.fpv else None
        features = TOP_FEATURES * self.spec.top + FPV_FEATURES * self.spec.fpv
        self.head: nn.Module = DuelingHead(features) if self.spec.dueling else SingleHead(features)
        self.input_format = torch.contiguous_format

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """A uint8 stack ``[B, 4, 64, 64]`` on this network's device, in its memory format."""
        device = next(self.parameters()).device
        return frames.to(device, non_blocking=True).contiguous(memory_format=self.input_format)

    def features(self, top: torch.Tensor, fpv: torch.Tensor) -> torch.Tensor:
        """The joined feature vector: ``[B, 704]`` for two streams, 128 or 576 for one."""
        parts = []
        if self.top is not None:
            parts.append(self.top(scaled(top)))  # [B, 128]
        if self.fpv is not None:
            parts.append(self.fpv(scaled(fpv)))  # [B, 576]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def forward(self, top: torch.Tensor, fpv: torch.Tensor) -> torch.Tensor:
        """uint8 ``[B, 4, 64, 64]`` each -> float32 ``[B, 3]``."""
        out: torch.Tensor = self.head(self.features(top, fpv))
        return out


def weights_to_bytes(net: QNetwork, dtype: torch.dtype = torch.float32) -> bytes:
    """The network's tensors as safetensors bytes (contiguous, on the CPU, in ``dtype``: float32,
    or bfloat16 for actors whose forward runs under bf16 autocast, :func:`load_weights`): no
    pickle."""
    tensors = {k: v.detach().to("cpu", dtype).contiguous() for k, v in net.state_dict().items()}
    return bytes(safetensors.torch.save(tensors))


def load_weights(net: QNetwork, data: bytes, bf16: bool = False) -> None:
    """Load safetensors bytes into ``net``: the same names and shapes, float32 (or bfloat16 where
    ``bf16``), every value finite; ``ValueError`` naming the first mismatch (``net`` is then
    unchanged).

    ``bf16`` is for a network whose forward runs under bf16 autocast: autocast rounds every
    weight to bf16 before its convolution or matrix product, so bf16 weights give the very
    Q-values the float32 ones would, from half the bytes, whether widened exactly into float32
    parameters or held in a network kept in bf16 (:func:`to_bf16`); ``tests/test_model.py``
    compares them. Float32 weights loaded into a bf16 network are rounded as autocast rounds."""
    dtypes = (torch.float32, torch.bfloat16) if bf16 else (torch.float32,)
    try:
        given = safetensors.torch.load(data)
    except Exception as exc:  # safetensors raises its own error types
        raise ValueError(f"not safetensors data ({exc})") from exc
    expected = net.state_dict()
    if set(given) != set(expected):
        missing = sorted(set(expected) - set(given))[:3]
        extra = sorted(set(given) - set(expected))[:3]
        raise ValueError(f"tensors differ: missing {missing}, unexpected {extra}")
    for key, value in given.items():
        if value.shape != expected[key].shape:
            raise ValueError(
                f"{key}: shape {tuple(value.shape)}, expected {tuple(expected[key].shape)}"
            )
        if value.dtype not in dtypes:
            expected_dtypes = " or ".join(str(d) for d in dtypes)
            raise ValueError(f"{key}: dtype {value.dtype}, expected {expected_dtypes}")
    names = list(expected)
    values = [given[k] for k in names]
    # Few calls into torch, each over every tensor: an actor applies weights on its own thread
    # while the step loop holds the GIL, and each call gives the GIL up and must win it back
    # (against a thread stepping a simulator, a median 0.4-0.7 s for the ~40 calls of a
    # per-tensor load, ~80 ms for these; alone, ~4 ms either way).
    # A NaN or an infinity makes a tensor's norm non-finite; finite norms are proof enough, and
    # a non-finite one (also an overflow of finite values) is settled value by value.
    norms = torch.stack(torch._foreach_norm(values, 2, dtype=torch.float32))
    if not bool(torch.isfinite(norms).all()):
        for key, value, norm in zip(names, values, norms.tolist(), strict=True):
            if not math.isfinite(norm) and not bool(torch.isfinite(value).all()):
                raise ValueError(f"{key}: holds NaN or infinite values")
    with torch.no_grad():  # load_state_dict's checks are made above; one copy for all
        torch._foreach_copy_([expected[k] for k in names], values)


def to_bf16(net: QNetwork) -> QNetwork:
    """``net``, converted in place, with its parameters in bfloat16, for a forward under bf16
    autocast (an actor's): the same Q-values, bit for bit, as the float32 network under
    autocast, which rounds each weight to bf16 on every call; kept in bf16, the weights are not
    cast again at each forward (a batch-8 forward of tfdueling on one CPU core: ~4.4 -> 3.0
    ms)."""
    converted: QNetwork = net.to(torch.bfloat16)
    return converted


def build_network(
    variant: str, device: str | torch.device = "cpu", channels_last: bool | None = None
) -> QNetwork:
    """A freshly initialised network of ``variant`` on ``device``.

    ``channels_last`` (default: on CPU only) stores weights and inputs in that memory format;
    ``tfd bench learner`` measures both layouts.
    """
    net = QNetwork(variant).to(device)
    if channels_last is None:
        channels_last = torch.device(device).type == "cpu"
    net.input_format = torch.channels_last if channels_last else torch.contiguous_format
    net.to(memory_format=net.input_format)  # type: ignore[call-overload]
    return net
