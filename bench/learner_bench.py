"""``tfd bench learner``: learner updates/s (batch 32) per variant on resident tensors, and the
ratio of a full local training step (sample from the frame-once store, decompress, build tensors,
update) to a bare update, timed alternately one update at a time in the same run.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from common.batch import Batch, decode
from common.codec import compress
from common.config import Config
from common.model import VARIANTS
from services.actor.env import MultiRobotEnv
from services.learner.update import Learner
from services.replay.storage import FrameStore

FILL_TRANSITIONS = 2000
SETTINGS: tuple[tuple[str, bool, Literal["fp32", "bf16"]], ...] = (  # name, layout, precision
    ("contiguous fp32", False, "fp32"),
    ("channels_last fp32", True, "fp32"),
    ("channels_last bf16", True, "bf16"),
)


def resident_batch(batch: int, px: int = 64, depth: int = 4, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)

    def frames() -> torch.Tensor:
        return torch.randint(0, 256, (batch, depth, px, px), dtype=torch.uint8, generator=g)

    return Batch(
        frames(), frames(), frames(), frames(),
        actions=torch.randint(0, 3, (batch,), generator=g),
        rewards=torch.randn(batch, generator=g),
        discounts=torch.full((batch,), 0.99),
        ids=torch.arange(batch),
        weights=torch.ones(batch),
    )  # fmt: skip


def fill_store(config: Config, transitions: int, seed: int = 0) -> FrameStore:
    """A store filled by random play in the real simulator."""
    env = MultiRobotEnv(config.world, config.reward)
    store = FrameStore(transitions, config.world.frame_stack)
    rng = np.random.default_rng(seed)
    codec = config.replay.codec
    try:
        while store.inserted < transitions:
            obs, _ = env.reset()
            for i, a in enumerate(env.possible_agents):
                store.begin_episode(
                    i, compress(obs[a]["top"], codec), compress(obs[a]["fpv"], codec)
                )
            while env.agents and store.inserted < transitions:
                actions = {a: int(rng.integers(3)) for a in env.agents}
                obs, rewards, terms, truncs, _ = env.step(actions)
                for i, a in enumerate(env.possible_agents):
                    store.append(
                        i, compress(obs[a]["top"], codec), compress(obs[a]["fpv"], codec),
                        actions[a], rewards[a],
                        terminal=terms[a], truncated=truncs[a],
                    )  # fmt: skip
    finally:
        env.close()
    return store


@dataclass(frozen=True)
class LearnerBench:
    updates_per_s: dict[str, float]  # per variant, as configured
    settings_per_s: dict[str, float]  # tfdueling under each memory layout and precision
    full_step_per_s: float
    bare_update_per_s: float

    @property
    def ratio(self) -> float:
        return self.full_step_per_s / self.bare_update_per_s


def _time(fn: object, count: int) -> float:
    start = time.perf_counter()
    for _ in range(count):
        fn()  # type: ignore[operator]
    return time.perf_counter() - start


def run(
    config: Config,
    updates: int = 20,
    rounds: int = 5,
    fill: int = FILL_TRANSITIONS,
    progress: bool = True,
) -> LearnerBench:
    cfg = config.learner
    batch = resident_batch(cfg.batch_size, config.world.image_px, config.world.frame_stack)
    rates: dict[str, float] = {}
    for variant in VARIANTS:
        learner = Learner(dataclasses.replace(cfg, variant=variant))  # type: ignore[arg-type]
        _time(lambda: learner.update(batch), 3)  # noqa: B023 - warm-up of this learner
        seconds = _time(lambda: learner.update(batch), updates)  # noqa: B023
        rates[variant] = updates / seconds
        if progress:
            print(f"bench learner: {variant}: {rates[variant]:.2f} updates/s", file=sys.stderr)
    settings: dict[str, float] = {}
    for name, channels_last, precision in SETTINGS:
        setting = dataclasses.replace(
            cfg, variant="tfdueling", channels_last=channels_last, precision=precision
        )
        learner = Learner(setting)
        _time(lambda: learner.update(batch), 3)  # noqa: B023
        settings[name] = updates / _time(lambda: learner.update(batch), updates)  # noqa: B023
        if progress:
            print(f"bench learner: tfdueling {name}: {settings[name]:.2f}/s", file=sys.stderr)
    if progress:
        print(
            f"bench learner: filling a store with {fill} real transitions",
            file=sys.stderr,
        )
    store = fill_store(config, fill)
    rng = np.random.default_rng(0)
    learner = Learner(cfg)

    def full() -> None:
        sample = store.sample(rng, cfg.batch_size)
        learner.update(decode(sample, cfg.gamma, config.world.image_px, config.replay.codec))

    _time(full, 3)
    full_s = bare_s = 0.0
    total = updates * rounds
    for _ in range(total):  # alternate one by one: both see the same machine load
        full_s += _time(full, 1)
        bare_s += _time(lambda: learner.update(batch), 1)
    return LearnerBench(rates, settings, total / full_s, total / bare_s)


def format_report(result: LearnerBench, device: str) -> str:
    lines = [f"updates/s, batch 32, {device}, {torch.get_num_threads()} threads"]
    lines += [f"  {variant:10} {rate:8.2f}" for variant, rate in result.updates_per_s.items()]
    lines.append("tfdueling by memory layout and precision:")
    lines += [f"  {name:20} {rate:8.2f}" for name, rate in result.settings_per_s.items()]
    lines.append(
        f"full local step {result.full_step_per_s:.2f}/s vs "
        f"bare update {result.bare_update_per_s:.2f}/s: "
        f"ratio {result.ratio:.3f} (target >= 0.9)"
    )
    return "\n".join(lines)
