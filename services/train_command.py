"""``tfd train``: train a network. With --local: the simulator, a frame-once replay and the learner
in one process (all of Algorithm 1), writing
runs/<run>/{config.toml,episodes.jsonl,learner.jsonl,checkpoint.safetensors}. A run folder with a
checkpoint is resumed unless --fresh. It stops at --steps/--seconds, on Ctrl-C or SIGTERM, always
leaving a checkpoint. The distributed system is ``tfd up``.
"""

from __future__ import annotations

import argparse
import sys

from common.cliargs import add_config_args, add_run_arg, resolve, run_override


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--local", action="store_true", help="single-process training (required)")
    add_run_arg(parser)
    parser.add_argument("--steps", type=int, metavar="N", help="stop after N environment steps")
    parser.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--fresh", action="store_true", help="discard the run's earlier record")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.learner.update import BadUpdatesError
    from services.local import Trainer

    if not args.local:
        print(
            "tfd train: give --local (one process); the distributed system is `tfd up`",
            file=sys.stderr,
        )
        return 2
    config = resolve(args, *run_override(args))
    trainer = Trainer(config, fresh=args.fresh)
    print(f"training {config.learner.variant} in {trainer.record.dir}", file=sys.stderr)
    try:
        counters = trainer.run(max_env_steps=args.steps, max_seconds=args.seconds)
    except BadUpdatesError as exc:
        print(f"tfd train: {exc}", file=sys.stderr)
        return 1
    print(
        f"stopped after {counters.global_step} env steps, {trainer.learner.updates} updates, "
        f"{counters.episodes} episodes; checkpoint {trainer.record.checkpoint}"
    )
    return 0
