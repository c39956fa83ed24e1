"""``tfd join``: start this host's actors in a run that is up elsewhere: fetch the run's
configuration from its learner, write it under runs/<run>/, and run N actors under supervisord
with ids they claim themselves (never two hosts on one id); the console shows this host's actors
as `tfd up` shows the run. See docs/operations.md.
"""

from __future__ import annotations

import argparse

from common.cliargs import add_config_args, add_quiet_arg, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect", required=True, metavar="ENDPOINT",
        help="the run's router, e.g. tls/HOST:7447 (with --set network.auth_dir=DIR)",
    )  # fmt: skip
    parser.add_argument("--run", required=True, metavar="NAME", help="the run to join")
    parser.add_argument("--actors", type=int, default=2, help="actors on this host (default 2)")
    parser.add_argument(
        "--wait", type=float, default=120.0, metavar="S",
        help="how long to wait for the run's learner to answer (default 120 s)",
    )  # fmt: skip
    add_quiet_arg(parser)
    parser.epilog = (
        "The run's configuration comes from its learner; this host's --set network.* (e.g. "
        "network.auth_dir, written by `tfd auth init`) and run.root_dir apply on top, and "
        "other --set keys override the run's for these actors only."
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.join import join

    if args.actors < 1:
        raise SystemExit("tfd join: --actors must be >= 1")
    local = resolve(args, f"network.connect={args.connect}", f"run.name={args.run}")
    overrides = [*args.overrides, f"network.connect={args.connect}"]
    return join(local, args.run, args.actors, overrides, args.wait, args.quiet)
