"""What a policy's forward costs an actor, timed alone (``tfd bench e2e``'s forward table): per
robot, by batch size, layout and precision, eager and compiled, on ``actor.device``."""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from common.model import QNetwork, build_network
from common.precision import candidates_on, torch_device

if TYPE_CHECKING:
    from services.actor.policy import Forward


def say(msg: str) -> None:
    print(f"bench e2e: {msg}", file=sys.stderr, flush=True)


def policy_ms_per_sample(
    variant: str, compiled: bool = False, batches: tuple[int, ...] = (1, 2, 4, 8, 16),
    reps: int = 30, device: str = "cpu",
) -> dict[str, dict[str, float]]:  # fmt: skip
    """What a forward pass costs an actor (one torch thread), per robot, in three settings:
    whether batching more robots, channels_last or bf16 could close the gap to the simulator;
    with ``compiled`` (``actor.compile`` not "off"), also both channels_last precisions through
    ``torch.compile`` (a graph per batch size, compiled before it is timed). bf16 runs as an
    actor runs it: under autocast, on a network kept in bf16 (16: the default actor's batch,
    8 simulators of 2 robots). On ``device`` (``actor.device``): a CUDA device times the mean
    of ``reps`` calls between two synchronisations (its calls run asynchronously), from uint8
    frames already on it; bf16 is left out where the GPU has none. A compiled setting that
    fails to compile (no Triton for a GPU, say) is left out, said on stderr."""
    import torch

    from common.model import to_bf16
    from services.actor.policy import compiled_forward, eager_forward

    dev = torch_device(device, "actor.device")
    cuda = dev.type == "cuda"
    settings: list[tuple[str, bool, bool, Forward]] = [
        ("contiguous_fp32", False, False, eager_forward),
        ("channels_last_fp32", True, False, eager_forward),
        ("channels_last_bf16", True, True, eager_forward),
    ]
    if compiled:
        settings += [("channels_last_fp32_compiled", True, False, compiled_forward()),
                     ("channels_last_bf16_compiled", True, True, compiled_forward())]  # fmt: skip
    if "bf16" not in candidates_on(dev):
        settings = [row for row in settings if not row[2]]
    sync = functools.partial(torch.cuda.synchronize, dev) if cuda else (lambda: None)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out: dict[str, dict[str, float]] = {}
    try:
        for name, channels_last, bf16, forward in settings:
            net = build_network(variant, dev, channels_last=channels_last).eval()
            net = to_bf16(net) if bf16 else net
            try:
                row = {str(b): _forward_ms(net, forward, b, reps, bf16, sync) for b in batches}
            except Exception as exc:  # dynamo and inductor raise errors of many types
                if forward is eager_forward:
                    raise
                why = (str(exc).strip().splitlines() or [""])[0][:200]
                say(f"{name} left out: torch.compile failed on {dev}: {type(exc).__name__}: {why}")
                continue
            out[name] = row
    finally:
        torch.set_num_threads(threads)
    return out


def _forward_ms(
    net: QNetwork, forward: Forward, batch: int, reps: int, bf16: bool, sync: Callable[[], None]
) -> float:
    """ms per robot of ``forward(net, ...)`` on a batch of ``batch`` random frames, on the
    network's device, after two warm-up calls (and the compile, where compiled)."""
    import torch

    dev = next(net.parameters()).device
    frames = torch.randint(0, 256, (batch, 4, 64, 64), dtype=torch.uint8, device=dev)
    with torch.inference_mode(), torch.autocast(dev.type, torch.bfloat16, enabled=bf16):
        for _ in range(2):
            forward(net, net.prepare(frames), net.prepare(frames))
        sync()
        start = time.perf_counter()
        for _ in range(reps):
            forward(net, net.prepare(frames), net.prepare(frames))
        sync()
    return (time.perf_counter() - start) / reps / batch * 1e3
