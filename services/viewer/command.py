"""``tfd viewer``: subscribe to the run's telemetry (robot poses, moving obstacles, targets,
observation images, episode results) and the services' figures, and draw them in Rerun: each
actor's arena with trajectories, the images, and plots of score, successes in the last 100
episodes, length, collisions, learner loss, mean Q, updates/s, replay size and rates, actor
steps/s and weights lag. Serves the web viewer on viewer.web_port and the data on
viewer.grpc_port, both on viewer.host alone (the Rerun CLI, as a child process), and prints the
address to open. ``tfd up`` starts it. Exit codes: 0 stopped, 1 the Rerun server exited on its
own, 2 a port taken or bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.cliargs import add_config_args, log_to_stderr, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--save", type=Path, metavar="FILE.rrd", help="also record everything to this file"
    )
    parser.add_argument(
        "--no-serve", action="store_true", help="do not serve the web viewer (needs --save)"
    )
    parser.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.viewer import node

    log_to_stderr()
    if args.no_serve and args.save is None:
        print(
            "tfd viewer: --no-serve needs --save FILE.rrd (else nothing is kept)", file=sys.stderr
        )
        return 2
    return node.main(resolve(args), args.save, not args.no_serve, args.seconds)
