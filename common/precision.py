"""Devices and precisions, chosen where the code runs.

``precision = "auto"`` (``learner.precision``, ``actor.precision``) times each candidate of
:data:`CANDIDATES` on the actual device at start and keeps the fastest: bf16 autocast is faster
than fp32 for the learner's update on a CPU with AMX, but slower on one with AVX-512 only, so no
fixed choice is right for every machine. :func:`choose` runs a timer over
the candidates in alternation (two rounds, the better round of each counts, so a noisy moment
on a shared machine does not decide; the second only when the first took under
:data:`ROUNDS_WITHIN_S`, so a loaded machine still starts in seconds) and remembers its
choice for the process, by what was timed (:func:`choose` with the same ``key`` again returns
the same choice without timing).

:func:`torch_device` turns ``"cpu"``/``"cuda[:N]"`` into a device, or a
:class:`~common.config.ConfigError` naming the key when CUDA is asked for and torch sees none.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

import torch

from common.config import ConfigError

log = logging.getLogger("tfd.precision")
CANDIDATES = ("fp32", "bf16")
ROUNDS = 2
ROUNDS_WITHIN_S = 2.0  # a second round only if the first took less (a loaded machine: one)
# An actor keeps bf16 while its forward is at most this much slower than fp32's: it then
# takes the learner's bfloat16 weights, half the bytes of every publication to carry and
# apply. At a batch of 1-2 robots the two forwards came within 15 % of each other on a CPU
# with AMX (so an even choice would split a run's actors between both payloads), and
# the forward is a small part of a step; where bf16 is ~2x slower (AVX-512 only) fp32 wins.
ACTOR_BF16_ALLOWANCE = 1.25


@dataclass(frozen=True)
class Choice:
    """The precision (or other setting) kept and what each candidate measured (ms per call:
    the better round's, :func:`time_calls`)."""

    precision: str
    ms: dict[str, float] = field(default_factory=dict)  # empty: not timed (a fixed setting)
    why: str = ""  # where it was not timed and not configured either: why it is this one

    def describe(self) -> str:
        if self.ms:
            each = ", ".join(f"{p} {ms:.2f} ms" for p, ms in self.ms.items())
            return f"{self.precision} (auto: {each}{'; ' + self.why if self.why else ''})"
        if self.why:
            return f"{self.precision} ({self.why})"
        return f"{self.precision} (as configured)"


_chosen: dict[Hashable, Choice] = {}


def choose(
    key: Hashable,
    timer: Callable[[str], float],
    candidates: tuple[str, ...] = CANDIDATES,
    allowance: dict[str, float] | None = None,
) -> Choice:
    """The fastest of ``candidates`` by ``timer(precision)`` (seconds per call, warmed up by
    the timer itself); remembered under ``key`` for this process. ``allowance`` lets a
    candidate that saves elsewhere be that much slower and still be kept: its time is divided
    by it before the comparison (an actor's bf16, :data:`ACTOR_BF16_ALLOWANCE`).

    A candidate whose timer raises (a kernel the device lacks, say) is left out, logged, and
    named in the choice's ``why``; if every one raises, the last error is raised."""
    if key in _chosen:
        return _chosen[key]
    best: dict[str, float] = {}
    failed: dict[str, Exception] = {}
    start = time.perf_counter()
    for _ in range(ROUNDS):
        for p in candidates:
            if p in failed:
                continue
            try:
                best[p] = min(best.get(p, math.inf), timer(p))
            except Exception as exc:  # torch raises errors of many types
                log.warning("%s left out of the choice of %s: %s: %s", p, "/".join(candidates),
                            type(exc).__name__, str(exc).strip()[:200])  # fmt: skip
                failed[p] = exc
                best.pop(p, None)
        if time.perf_counter() - start > ROUNDS_WITHIN_S:
            break
    if not best:
        raise failed[candidates[-1]]
    allow = allowance or {}
    kept = min(best, key=lambda p: best[p] / allow.get(p, 1.0))
    why = f"{', '.join(failed)} failed to run" if failed else ""
    choice = Choice(kept, {p: 1e3 * s for p, s in best.items()}, why)
    _chosen[key] = choice
    return choice


def candidates_on(device: torch.device) -> tuple[str, ...]:
    """What may run on ``device``: on a GPU, bf16 only where it has bf16 of its own (compute
    capability 8.0 and up; torch also calls one that only emulates it "supported", and cuDNN
    has no bf16 convolutions there)."""
    if device.type == "cuda":
        with torch.cuda.device(device):
            if not torch.cuda.is_bf16_supported(including_emulation=False):
                return ("fp32",)
    return CANDIDATES


def time_calls(
    call: Callable[[], object], warmup: int, seconds: float, device: torch.device
) -> float:
    """Seconds per ``call()`` after ``warmup`` calls, calling for at least ``seconds`` (and at
    least once). On a CPU, the fastest call: one the scheduler paused for another process says
    nothing of the precision, and on a loaded host most windows hold such a pause (four actors
    timing at once on two cores chose fp32 or bf16 at random by the mean). On a GPU
    (``device``, the one the calls run on), the mean over the window between two
    synchronisations of it: its calls run asynchronously."""
    for _ in range(warmup):
        call()
    if device.type != "cuda":
        fastest, start = math.inf, time.perf_counter()
        while fastest == math.inf or time.perf_counter() - start < seconds:
            began = time.perf_counter()
            call()
            fastest = min(fastest, time.perf_counter() - began)
        return fastest
    torch.cuda.synchronize(device)
    n, start = 0, time.perf_counter()
    while n < 1 or time.perf_counter() - start < seconds:
        call()
        n += 1
    torch.cuda.synchronize(device)
    return (time.perf_counter() - start) / n


def torch_device(name: str, key: str) -> torch.device:
    """``name`` as a torch device.

    Raises:
        ConfigError: ``cuda`` asked for, and torch sees no CUDA device (say which torch build).
    """
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = torch.version.cuda or "none: a CPU-only build"
            raise ConfigError(
                f"{key} = {name!r}, but torch {torch.__version__} sees no CUDA device (its CUDA "
                f"version: {build}); set {key} = 'cpu', or install a CUDA build of torch",
                key,
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(
                f"{key} = {name!r}, but only {torch.cuda.device_count()} CUDA devices exist", key
            )
    return device
