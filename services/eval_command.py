"""``tfd eval``: the paper's test protocol on a checkpoint (docs/paper.md §5): successes out of N
test episodes from random start poses, and the cumulative success curve of Fig. 8. The world and
the test epsilon (exploration.eval_epsilon) are those of the config saved in the checkpoint
unless --preset/--config/--set say otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from common.cliargs import (
    add_config_args,
    add_test_protocol_args,
    config_given,
    eval_epsilon,
    resolve,
)
from common.config import WorldConfig
from services.evaluate import EVAL_SEED, EvalResult, evaluate, load_policy
from services.learner.checkpoint import CheckpointError

if TYPE_CHECKING:
    from services.viewer.recorder import RerunDrawer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", type=Path, required=True, metavar="PATH", help="a checkpoint"
    )
    add_test_protocol_args(parser)
    parser.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        help=f"seed of the start poses: episode k starts from seed + k (default {EVAL_SEED})",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object: successes, episodes, cumulative, variant, robots, checkpoint",
    )
    parser.add_argument(
        "--record",
        type=Path,
        metavar="FILE.rrd",
        help="record the test episodes for Rerun (poses each step, images, results)",
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    try:
        net, saved = load_policy(args.checkpoint)
    except CheckpointError as exc:
        print(f"tfd eval: {exc}", file=sys.stderr)
        return 2
    config = resolve(args) if config_given(args) else saved
    eps = eval_epsilon(args, config)
    recorder = _recorder(args, config.world)
    try:
        result = evaluate(
            net, config.world, saved.reward, args.episodes, eps, args.seed, recorder=recorder
        )
    finally:
        if recorder is not None:
            recorder.close()
            print(f"tfd eval: recorded to {args.record}", file=sys.stderr)
    if args.json:
        labels = {"variant": saved.learner.variant, "robots": config.world.num_robots}
        print(json.dumps({**result.as_dict(), **labels, "checkpoint": str(args.checkpoint)}))
    else:
        _print_result(result, eps)
    return 0


def _recorder(args: argparse.Namespace, world: WorldConfig) -> RerunDrawer | None:
    if args.record is None:
        return None
    from services.viewer.recorder import RerunDrawer

    return RerunDrawer.to_file(args.record, world, f"eval-{args.checkpoint.stem}")


def _print_result(result: EvalResult, eps: float) -> None:
    print(f"{result.successes} successes out of {result.episodes} episodes (epsilon {eps})")
    print("cumulative: " + " ".join(str(n) for n in result.cumulative))
