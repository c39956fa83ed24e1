"""``tfd preview``: reset a world and write one PNG: the rendered top view (robots numbered) and,
for each robot, its top crop s_T and first-person frame s_F as the network sees them
(docs/paper.md §3).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common.cliargs import add_config_args, resolve
from common.config import MAX_ROBOTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.png", help="PNG to write")
    parser.add_argument(
        "--robots", type=int, metavar="N", help=f"robots (and targets), 1-{MAX_ROBOTS}"
    )
    parser.add_argument(
        "--seed", type=int, metavar="S", help="seed of the scene layout and of the start poses"
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.actor.preview import write_preview

    extra = []
    if args.robots is not None:
        extra.append(f"world.num_robots={args.robots}")
    if args.seed is not None:
        extra += [f"world.scene_seed={args.seed}", f"world.seed={args.seed}"]
    config = resolve(args, *extra)
    out = write_preview(config.world, args.out)
    n = config.world.num_robots
    print(f"wrote {out} ({n} robot{'s' * (n != 1)}, scene_seed {config.world.scene_seed})")
    return 0
