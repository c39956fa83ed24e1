"""``tfd bench learn``: evidence that the system learns. Train a preset (``smoke`` unless
--preset/--config say otherwise) on this machine for a fixed wall-clock budget with the local
trainer, then run the test protocol (--episodes, at exploration.eval_epsilon unless --epsilon) for
the trained network and for the uniform-random policy on the same start poses. Target: greedy
successes >= 3x random's and >= 20 %.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import config as cfgmod
from common.cliargs import add_config_args
from common.config import Config
from services.evaluate import EvalResult, evaluate
from services.local import Trainer


@dataclass(frozen=True)
class LearnBench:
    train_seconds: float
    env_steps: int
    updates: int
    episodes: int
    greedy: EvalResult
    random: EvalResult
    curve: list[tuple[float, int, int]]  # (time s, global step, successes in the last 100)

    def as_dict(self) -> dict[str, Any]:
        g, r = self.greedy.successes, self.random.successes
        return {
            "train_seconds": round(self.train_seconds, 1),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "greedy": self.greedy.as_dict(),
            "random": self.random.as_dict(),
            "ratio": g / r if r else (float("inf") if g else 0.0),
            "curve": self.curve,
        }


def learning_curve(episodes_file: Path, points: int = 30) -> list[tuple[float, int, int]]:
    """Successes among the last 100 training episodes, at about ``points`` moments of the run."""
    rows = [json.loads(line) for line in episodes_file.read_text().splitlines() if line.strip()]
    if not rows:
        return []
    curve = []
    every = max(1, len(rows) // points)
    for k in range(every - 1, len(rows), every):
        window = rows[max(0, k - 99) : k + 1]
        curve.append((rows[k]["time"], rows[k]["global_step"], sum(r["success"] for r in window)))
    return curve


def measure(config: Config, seconds: float, episodes: int, eps: float) -> LearnBench:
    trainer = Trainer(config, fresh=True)
    counters = trainer.run(max_seconds=seconds)
    print(f"bench learn: trained {counters.elapsed_s:.0f}s; evaluating", file=sys.stderr)
    net = trainer.learner.online.eval()
    greedy = evaluate(net, config.world, config.reward, episodes, eps)
    random = evaluate(None, config.world, config.reward, episodes, 1.0)
    return LearnBench(
        counters.elapsed_s, counters.global_step, trainer.learner.updates, counters.episodes,
        greedy, random, learning_curve(trainer.record.paths.episodes),
    )  # fmt: skip


def format_report(result: LearnBench) -> str:
    d = result.as_dict()
    lines = [
        f"trained {d['train_seconds']}s: {d['env_steps']} env steps, {d['updates']} updates, "
        f"{d['episodes']} episodes",
        "learning curve (time s, env step, successes in the last 100 training episodes):",
    ]
    lines += [f"  {t:8.0f} {s:8d} {n:4d}" for t, s, n in result.curve]
    lines.append(
        f"test, {result.greedy.episodes} episodes: greedy {result.greedy.successes} successes, "
        f"random {result.random.successes}; ratio {d['ratio']:.2f} (target >= 3 and >= 20 %)"
    )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=1500.0, help="training budget (1500)")
    parser.add_argument("--episodes", type=int, default=100, help="test episodes (default 100)")
    parser.add_argument(
        "--epsilon", type=float,
        help="exploration of the test episodes (default: the config's exploration.eval_epsilon)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    preset = args.preset or (None if args.config else "smoke")
    config = cfgmod.load(preset, args.config, ["run.name=bench-learn", *args.overrides])
    eps = config.exploration.eval_epsilon if args.epsilon is None else args.epsilon
    result = measure(config, args.seconds, args.episodes, eps)
    print(json.dumps(result.as_dict(), indent=2) if args.json else format_report(result))
    return 0
