"""``tfd bench learner``: learner updates/s per variant on resident tensors (at
``learner.batch_size``, 32 by default, and at each of ``--batch-sizes``), and the ratio of a full
local training step (sample from the frame-once store, decompress, build tensors, update) to a
bare update (target >= 0.9), timed alternately one update at a time in the same run.
--set learner.device=cuda measures a GPU (``--batch-sizes 256`` adds the batch a GPU is run at).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bench import harness
from common.batch import Batch, to_batch
from common.cliargs import add_config_args, resolve
from common.codec import compress
from common.config import Config
from common.model import VARIANTS
from common.precision import candidates_on, torch_device
from common.transition import RobotStep
from services.actor.env import MultiRobotEnv
from services.learner.update import Learner, synthetic_batch
from services.replay.storage import FrameStore

FILL_TRANSITIONS = 2000
MAX_BATCH = 4096  # --batch-sizes: the largest
SETTINGS: tuple[tuple[str, bool, Literal["fp32", "bf16"]], ...] = (  # name, layout, precision
    ("contiguous fp32", False, "fp32"),
    ("channels_last fp32", True, "fp32"),
    ("channels_last bf16", True, "bf16"),
)


def settings_on(device: torch.device) -> list[tuple[str, bool, Literal["fp32", "bf16"]]]:
    """:data:`SETTINGS` as they run on ``device``: a GPU's learner keeps the contiguous layout
    (``channels_last`` is for the CPU), and bf16 only where the GPU has it."""
    if device.type == "cpu":
        return list(SETTINGS)
    return [(f"contiguous {p}", False, p) for p in ("fp32", "bf16") if p in candidates_on(device)]


def resident_batch(batch: int, px: int = 64, frame_stack: int = 4, seed: int = 0) -> Batch:
    return synthetic_batch(batch, px, frame_stack, seed)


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
                    top, fpv = compress(obs[a]["top"], codec), compress(obs[a]["fpv"], codec)
                    step = RobotStep(i, top, fpv, actions[a], rewards[a], terms[a], truncs[a])
                    store.append(i, step)
    finally:
        env.close()
    return store


@dataclass(frozen=True)
class LearnerBench:
    # updates/s per batch size (learner.batch_size, then each further one asked for), per variant
    by_batch: dict[int, dict[str, float]]
    settings_per_s: dict[str, float]  # tfdueling under each memory layout and precision
    full_step_per_s: float
    bare_update_per_s: float

    @property
    def updates_per_s(self) -> dict[str, float]:
        """Per variant, at learner.batch_size."""
        return next(iter(self.by_batch.values()))

    @property
    def ratio(self) -> float:
        return self.full_step_per_s / self.bare_update_per_s


def _time(fn: object, count: int) -> float:
    start = time.perf_counter()
    for _ in range(count):
        fn()  # type: ignore[operator]
    return time.perf_counter() - start


def variant_rates(
    config: Config, batch_size: int, updates: int, progress: bool = True
) -> dict[str, float]:
    """Updates/s of each variant on a resident batch of ``batch_size``, after 3 warm-up
    updates. Each update reads its loss back to the host, so a GPU's are timed whole."""
    cfg = config.learner
    batch = resident_batch(batch_size, config.world.image_px, config.world.frame_stack)
    batch = batch.to(cfg.device)  # resident: on the device, as a GPU's would be
    rates: dict[str, float] = {}
    for variant in VARIANTS:
        learner = Learner(dataclasses.replace(cfg, variant=variant))  # type: ignore[arg-type]
        _time(lambda: learner.update(batch), 3)  # noqa: B023 - warm-up of this learner
        seconds = _time(lambda: learner.update(batch), updates)  # noqa: B023
        rates[variant] = updates / seconds
        if progress:
            print(
                f"bench learner: {variant}, batch {batch_size}: {rates[variant]:.2f} updates/s",
                file=sys.stderr,
            )
    return rates


def measure(
    config: Config, updates: int, rounds: int, fill: int, progress: bool = True,
    batch_sizes: tuple[int, ...] = (),
) -> LearnerBench:  # fmt: skip
    """The figures of :class:`LearnerBench`; ``batch_sizes``: more batch sizes to time each
    variant at, besides ``learner.batch_size`` (at which everything else is timed)."""
    cfg = config.learner
    device = torch_device(cfg.device, "learner.device")  # a missing GPU: the config error
    batch = resident_batch(cfg.batch_size, config.world.image_px, config.world.frame_stack)
    batch = batch.to(device)
    sizes = [cfg.batch_size, *(b for b in dict.fromkeys(batch_sizes) if b != cfg.batch_size)]
    by_batch = {b: variant_rates(config, b, updates, progress) for b in sizes}
    settings: dict[str, float] = {}
    for name, channels_last, precision in settings_on(device):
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
        sample = store.gather(rng.integers(store.size, size=cfg.batch_size))
        learner.update(to_batch(sample, cfg.gamma, config.world.image_px, config.replay.codec))

    _time(full, 3)
    full_s = bare_s = 0.0
    total = updates * rounds
    for _ in range(total):  # alternate one by one: both see the same machine load
        full_s += _time(full, 1)
        bare_s += _time(lambda: learner.update(batch), 1)
    return LearnerBench(by_batch, settings, total / full_s, total / bare_s)


def format_report(result: LearnerBench, device: str) -> str:
    lines = []
    for size, rates in result.by_batch.items():
        lines.append(f"updates/s, batch {size}, {device}, {torch.get_num_threads()} threads")
        lines += [f"  {variant:10} {rate:8.2f}" for variant, rate in rates.items()]
    first = next(iter(result.by_batch))
    lines.append(f"tfdueling by memory layout and precision (batch {first}):")
    lines += [f"  {name:20} {rate:8.2f}" for name, rate in result.settings_per_s.items()]
    lines.append(
        f"full local step {result.full_step_per_s:.2f}/s vs "
        f"bare update {result.bare_update_per_s:.2f}/s: "
        f"ratio {result.ratio:.3f} (target >= 0.9)"
    )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--updates", type=int, default=20, help="updates per timed block (20)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of --updates (default 5)")
    parser.add_argument(
        "--fill", type=int, default=FILL_TRANSITIONS,
        help=f"real transitions in the sampled store ({FILL_TRANSITIONS})",
    )  # fmt: skip
    parser.add_argument(
        "--batch-sizes", default="", metavar="B,...",
        help="more batch sizes to time each variant at, besides learner.batch_size (e.g. 256 on "
        "a GPU); the rest is timed at learner.batch_size",
    )  # fmt: skip
    harness.add_json_args(parser)
    add_config_args(parser)


def parse_sizes(text: str) -> tuple[int, ...] | None:
    """``--batch-sizes``: whole numbers 1-4096, comma-separated; None if it is not that."""
    try:
        sizes = tuple(int(b) for b in text.split(",") if b.strip())
    except ValueError:
        return None
    return sizes if all(1 <= b <= MAX_BATCH for b in sizes) else None


def run(args: argparse.Namespace) -> int:
    sizes = parse_sizes(args.batch_sizes)
    if sizes is None:
        print(
            f"tfd bench learner: --batch-sizes {args.batch_sizes!r}: whole numbers 1-{MAX_BATCH}",
            file=sys.stderr,
        )
        return 2
    config = resolve(args)
    result = measure(config, args.updates, args.rounds, args.fill, batch_sizes=sizes)
    if args.json:
        out = {
            "device": config.learner.device,
            "batch_size": config.learner.batch_size,
            "updates_per_s": {k: round(v, 3) for k, v in result.updates_per_s.items()},
            "updates_per_s_by_batch": {
                str(b): {k: round(v, 3) for k, v in rates.items()}
                for b, rates in result.by_batch.items()
            },
            "tfdueling_settings_per_s": {k: round(v, 3) for k, v in result.settings_per_s.items()},
            "full_step_per_s": round(result.full_step_per_s, 3),
            "bare_update_per_s": round(result.bare_update_per_s, 3),
            "ratio": round(result.ratio, 4),
        }
        harness.print_json(out, args)
    else:
        print(format_report(result, config.learner.device))
    return 0
