"""``tfd replay``: serve the run's replay over Zenoh: acknowledged chunk inserts (duplicates
stored once), sample queries, priority updates, stats and a status queryable, with the rate
limiter of [replay]. It snapshots to runs/<run>/replay.snap every replay.snapshot_interval_s and
on SIGTERM, and restores the snapshot at start.
"""

from __future__ import annotations

import argparse
import sys

from common.cliargs import add_config_args, log_to_stderr, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--start-empty",
        action="store_true",
        help="start empty if the snapshot is corrupt or does not match (the file is kept)",
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.replay import node
    from services.replay.snapshot import SnapshotError

    log_to_stderr()
    config = resolve(args)
    try:
        return node.main(config, start_empty=args.start_empty)
    except SnapshotError as exc:
        print(
            f"tfd replay: {exc}\n(the file is kept; pass --start-empty to start without it)",
            file=sys.stderr,
        )
        return 2
