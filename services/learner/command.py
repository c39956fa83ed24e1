"""``tfd learner``: train on mini-batches sampled from the replay (prefetched, decoded off the
training thread), send priorities back when the replay is prioritised, publish weights every
learner.publish_every_updates, checkpoint to runs/<run>/checkpoint.safetensors every
learner.checkpoint_interval_s and on SIGTERM, and resume from that checkpoint at start.
"""

from __future__ import annotations

import argparse

from common.cliargs import add_config_args, log_to_stderr, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--updates", type=int, metavar="N", help="stop after N updates")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.learner import node

    log_to_stderr()
    return node.main(resolve(args), args.updates)
