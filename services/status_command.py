"""``tfd status``: list the run's live services (liveliness tokens) and ask each for its figures:
replay size, inserted, sampled; learner updates and weights version; the viewer's messages drawn
and dropped; each actor's env steps, episodes, weights version and steps/s.
"""

from __future__ import annotations

import argparse
import sys

from common.cliargs import add_config_args, add_run_arg, resolve, run_override


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arg(parser)
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="router endpoint to ask through (default: the config's network.connect)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services import up

    extra = run_override(args)
    if args.connect:
        extra.append(f"network.connect={args.connect}")
    import zenoh

    config = resolve(args, *extra)
    try:
        result = up.status(config)
    except zenoh.ZError as exc:  # no router there, or the login refused
        where = config.network.connect or up.ROUTER_ENDPOINT
        print(f"tfd status: cannot reach the run's router at {where} ({exc})", file=sys.stderr)
        return 1
    print(up.status_json(result) if args.json else up.format_status(result))
    return 0
