"""``tfd replay``: serve the run's replay over Zenoh: acknowledged chunk inserts (duplicates
stored once), sample queries, priority updates, stats and a status queryable, with the rate
limiter of [replay]. Every accepted chunk is appended to the log in runs/<run>/replay/ before it
is acknowledged. It snapshots to runs/<run>/replay.snap every replay.snapshot_interval_s (or once
replay.snapshot_log_bytes of log have piled up) and on SIGTERM, and at start restores the
snapshot and replays the log written after it.
"""

from __future__ import annotations

import argparse
import sys

from common.cliargs import add_config_args, log_to_stderr, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--start-empty",
        action="store_true",
        help="start empty if the snapshot or the log is corrupt or does not match (the files "
        "are kept, moved to runs/<run>/replay-damaged/)",
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    from services.replay import node
    from services.replay.log import LogError
    from services.replay.snapshot import SnapshotError

    log_to_stderr()
    config = resolve(args)
    try:
        return node.main(config, start_empty=args.start_empty)
    except (SnapshotError, LogError) as exc:
        lesser = (
            ", or --set replay.log_recovery=keep-before-damage to keep the records before the "
            "damage"
            if isinstance(exc, LogError)
            else ""
        )
        print(
            f"tfd replay: {exc}\n(the files are kept; pass --start-empty to start without "
            f"them{lesser})",
            file=sys.stderr,
        )
        return 2
