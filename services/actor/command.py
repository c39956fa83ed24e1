"""``tfd actor``: step one simulator with epsilon-greedy actions from a CPU copy of the network,
send each robot's steps to the replay as acknowledged chunks (kept and resent until acknowledged;
when the buffer is full the actor waits and says so), apply the learner's weights between steps,
publish robot poses. Prints its counters as JSON at exit.
"""

from __future__ import annotations

import argparse

from common.cliargs import add_config_args, log_to_stderr, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", type=int, default=0, help="actor id, unique in the run (0)")
    parser.add_argument("--steps", type=int, metavar="N", help="stop after N environment steps")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.actor import node

    log_to_stderr()
    return node.main(resolve(args), args.id, args.steps)
