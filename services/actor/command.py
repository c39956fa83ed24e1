"""``tfd actor``: step ``actor.envs`` simulators (with overlap, in a process of their own) with
epsilon-greedy actions from a copy of the network, send each robot's steps to the replay as
acknowledged chunks (kept, spooled and resent until acknowledged; under back-pressure the actor
waits), apply the learner's weights as they arrive, publish robot poses. Prints its counters as
JSON at exit. ``--id auto`` claims a free id.
"""

from __future__ import annotations

import argparse

from common.cliargs import add_config_args, log_to_stderr, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--id", default="0", metavar="ID",
        help="actor id, unique in the run (0); 'auto' claims the lowest free one",
    )  # fmt: skip
    parser.add_argument(
        "--slot", type=int, metavar="K",
        help="with --id auto: reclaim the id this slot had before, when it is free (its spool)",
    )  # fmt: skip
    parser.add_argument("--steps", type=int, metavar="N", help="stop after N environment steps")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.actor import node

    log_to_stderr()
    if args.id == "auto":
        return node.main_auto(resolve(args), args.slot, args.steps)
    if not args.id.isdigit():
        raise SystemExit(f"tfd actor: --id {args.id!r}: give a number >= 0 or 'auto'")
    return node.main(resolve(args), int(args.id), args.steps)
