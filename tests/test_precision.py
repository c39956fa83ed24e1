"""Precision chosen by measurement, and devices named in the config: the choice follows the
timer, is remembered per process, and the learner and the actor report what they run."""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch

from common import config as cfgmod
from common import precision
from common.config import ConfigError
from common.model import build_network
from services.actor.policy import choose_policy_precision
from services.learner.update import Learner, synthetic_batch
from tests.conftest import tfd


def test_the_faster_candidate_wins_and_the_choice_is_kept_for_the_process() -> None:
    timed: list[str] = []

    def timer(p: str) -> float:
        timed.append(p)
        return {"fp32": 0.004, "bf16": 0.002}[p] + (0.01 if len(timed) == 1 else 0.0)

    key = ("test", object())
    choice = precision.choose(key, timer)
    assert choice.precision == "bf16"
    assert timed == ["fp32", "bf16", "fp32", "bf16"]  # two rounds, alternating
    assert choice.ms == pytest.approx({"fp32": 4.0, "bf16": 2.0})  # the better round counts
    assert precision.choose(key, lambda p: 1.0) is choice and len(timed) == 4  # not timed again
    slow_bf16 = precision.choose(("test", 2), lambda p: {"fp32": 1.0, "bf16": 2.0}[p])
    assert slow_bf16.precision == "fp32"  # e.g. a CPU without AMX
    assert slow_bf16.describe() == "fp32 (auto: fp32 1000.00 ms, bf16 2000.00 ms)"
    assert precision.Choice("bf16").describe() == "bf16 (as configured)"


def test_a_candidate_that_fails_to_run_is_left_out_and_named() -> None:
    def timer(p: str) -> float:
        if p == "bf16":  # e.g. a GPU whose cuDNN has no bf16 convolution
            raise RuntimeError("no kernel for bf16 here")
        return 0.003

    choice = precision.choose(("test", "fails"), timer)
    assert choice.precision == "fp32" and set(choice.ms) == {"fp32"}
    assert choice.describe() == "fp32 (auto: fp32 3.00 ms; bf16 failed to run)"

    def neither(p: str) -> float:
        raise RuntimeError(f"{p} cannot run")

    with pytest.raises(RuntimeError, match="bf16 cannot run"):  # nothing left: the last error
        precision.choose(("test", "neither"), neither)


def test_an_allowance_keeps_a_candidate_that_is_slower_by_less() -> None:
    """An actor keeps bf16 while its forward is within ACTOR_BF16_ALLOWANCE of fp32's (it then
    takes weights of half the bytes), and drops it beyond."""
    allow = {"bf16": precision.ACTOR_BF16_ALLOWANCE}
    within = precision.ACTOR_BF16_ALLOWANCE * 0.95
    beyond = precision.ACTOR_BF16_ALLOWANCE * 1.05
    for n, (slower, kept) in enumerate(((within, "bf16"), (beyond, "fp32"))):
        times = {"fp32": 0.001, "bf16": 0.001 * slower}
        assert precision.choose(("allow", n), times.__getitem__, allowance=allow).precision == kept
        unallowed = precision.choose(("unallowed", n), times.__getitem__)
        assert unallowed.precision == "fp32"  # without it the faster wins
        assert unallowed.ms == pytest.approx({"fp32": 1.0, "bf16": slower})


def test_a_slow_first_round_is_the_only_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(precision, "ROUNDS_WITHIN_S", 0.0)  # any first round is "slow"
    timed: list[str] = []

    def timer(p: str) -> float:
        timed.append(p)
        return 1.0

    choice = precision.choose(("test", 3), timer)
    assert timed == ["fp32", "bf16"] and choice.precision == "fp32"


def test_a_cpu_call_paused_by_the_scheduler_does_not_count() -> None:
    """On a CPU each candidate counts by its fastest call: one call held up (as by another
    process taking the core) leaves the figure that of the rest."""
    calls: list[float] = []

    def call() -> None:
        calls.append(time.perf_counter())
        time.sleep(0.2 if len(calls) == 3 else 0.001)

    # the 3rd call ends the window
    seconds = precision.time_calls(call, 1, 0.05, torch.device("cpu"))
    assert len(calls) == 3 and 0.001 <= seconds < 0.01  # the mean of the two timed is 0.1


def test_learner_auto_times_both_on_the_device_and_trains_in_the_chosen_one() -> None:
    cfg = dataclasses.replace(cfgmod.load("smoke").learner, batch_size=4)
    assert cfg.precision == "auto"  # the smoke preset's, and the default
    learner = Learner(cfg)
    chosen = learner.precision
    assert chosen.precision in precision.CANDIDATES and set(chosen.ms) == {"fp32", "bf16"}
    assert all(ms > 0 for ms in chosen.ms.values())
    assert learner.cfg.precision == chosen.precision  # what _autocast reads
    assert learner.update(synthetic_batch(4)).applied
    fixed = Learner(dataclasses.replace(cfg, precision="fp32"))
    assert fixed.precision == precision.Choice("fp32") and fixed.precision.ms == {}


def test_policy_auto_times_the_forward_at_the_actors_batch() -> None:
    net = build_network("tfdueling").eval()
    choice = choose_policy_precision(net, 2)
    assert choice.precision in precision.CANDIDATES and set(choice.ms) == {"fp32", "bf16"}


def test_cuda_without_a_gpu_is_a_config_error_naming_the_key() -> None:
    if torch.cuda.is_available():
        assert precision.torch_device("cuda", "actor.device").type == "cuda"
        return
    with pytest.raises(ConfigError, match=r"actor.device = 'cuda', but torch .* no CUDA device"):
        precision.torch_device("cuda", "actor.device")
    assert precision.torch_device("cpu", "actor.device").type == "cpu"
    out = tfd("actor", "--preset", "smoke", "--set", "actor.device=cuda", timeout=120)
    assert out.returncode == 2 and "actor.device = 'cuda'" in out.stderr, out.stderr
    bad = tfd("config", "show", "--set", "actor.device=tpu", timeout=60)
    assert bad.returncode == 2 and "actor.device" in bad.stderr
