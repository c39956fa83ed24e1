"""``tfd up``: write runs/<run>/supervisord.conf for the router, the replay, the learner, the
viewer (when viewer.enabled) and N actors, and run supervisord in the foreground; the console
shows a progress line every run.progress_s (env steps, replay, learner, weights, episodes, any
service not well), each exit and restart, and at Ctrl-C what the stop waits for and what it
kept. Ctrl-C or
SIGTERM stops every service with SIGTERM (replay snapshot and learner checkpoint written); a
crashed service is restarted, and one that keeps exiting is named on the console and in
`tfd status` (a crash loop). --start-empty: the replay sets damaged files aside. A run whose
services are up already, or a router port that is taken, is refused before anything is
written. --role actors runs only actors, e.g. on a second machine with
--connect tcp/HOST:7447 (see docs/operations.md).
"""

from __future__ import annotations

import argparse

from common.cliargs import add_config_args, add_quiet_arg, add_run_arg, resolve, run_override
from services import up


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--actors", type=int, default=2,
        help="actors on this host (default 2; 0 with --role all: router, replay, learner and "
        "viewer only, the actors join from other hosts)",
    )  # fmt: skip
    add_run_arg(parser)
    parser.add_argument("--role", choices=["all", "actors"], default="all", help="what to run here")
    parser.add_argument(
        "--connect", default="", metavar="ENDPOINT",
        help="the router's endpoint (where --role all starts it, e.g. tls/0.0.0.0:7447 to take "
        "actors from other hosts: that needs network.auth_dir, see `tfd auth init`); default "
        f"network.connect, else the auth file's, else {up.ROUTER_ENDPOINT}",
    )  # fmt: skip
    parser.add_argument("--first-actor", type=int, default=0, help="id of this host's first actor")
    add_quiet_arg(parser)
    parser.add_argument(
        "--start-empty", action="store_true",
        help="the replay sets a damaged snapshot or log aside (in the run's replay-damaged/) "
        "and starts empty, as `tfd replay --start-empty` does",
    )  # fmt: skip
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    if args.actors < 0 or (args.actors == 0 and args.role == "actors"):
        raise SystemExit("tfd up: --actors must be >= 0, and >= 1 with --role actors")
    extra = run_override(args)
    if not any(item.strip().startswith("actor.actors=") for item in args.overrides):
        # the Ape-X ladder's rungs: this host's actors, unless told (actors that join others)
        extra = [*extra, f"actor.actors={max(args.first_actor + args.actors, 1)}"]
    config = resolve(args, *extra)
    router = args.connect or config.network.connect
    here = up.HostServices(
        args.role, args.actors, args.first_actor, router, start_empty=args.start_empty
    )
    return up.up(config, here, quiet=args.quiet)
