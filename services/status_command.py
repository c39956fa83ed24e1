"""``tfd status``: list the run's live services (liveliness tokens) and ask each for its figures:
replay size, inserted, sampled; learner updates and weights version; the viewer's messages drawn
and dropped; each actor's env steps, episodes, weights version and steps/s; each row says when
its service was last heard from. --watch asks again and redraws, for a run started anywhere.
"""

from __future__ import annotations

import argparse
import sys

from common.cliargs import add_config_args, add_run_arg, resolve, run_override
from common.config import Config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arg(parser)
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="router endpoint to ask through (default: the config's network.connect)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--watch", action="store_true",
        help="ask again every run.progress_s (or --every) and redraw, until Ctrl-C; each row "
        "says when its service was last heard from",
    )  # fmt: skip
    parser.add_argument(
        "--every", type=float, metavar="S", help="with --watch: seconds between asks"
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services import up

    extra = run_override(args)
    if args.connect:
        extra.append(f"network.connect={args.connect}")
    import zenoh

    config = resolve(args, *extra)
    try:
        if args.watch:
            return watch(config, args.every or config.run.progress_s, args.json)
        result = up.status(config)
    except zenoh.ZError as exc:  # no router there, or the login refused
        where = config.network.connect or up.ROUTER_ENDPOINT
        print(f"tfd status: cannot reach the run's router at {where} ({exc})", file=sys.stderr)
        return 1
    print(up.status_json(result) if args.json else up.format_status(result))
    return 0


def watch(config: Config, every_s: float, as_json: bool) -> int:
    """``--watch`` until Ctrl-C or SIGTERM (either ends it with status 0)."""
    import signal
    import threading
    from types import FrameType

    from services.status_watch import watch as watch_status

    if every_s <= 0:
        raise SystemExit("tfd status: --every must be > 0")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return watch_status(config, every_s, stop, as_json)
