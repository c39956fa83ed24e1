"""``tfd logs [SERVICE] [-f]``: a run's service logs (runs/<run>/logs/ and supervisord's), one
service's or all of them interleaved by time, each line with its service's name; -f follows
what is appended. See services/logs.py.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path

from common.cliargs import add_config_args, add_run_arg, resolve, run_override
from common.run_record import RunPaths
from services.logs import LogFollower, interleave, log_files, read_lines

FOLLOW_S = 0.5  # how often -f looks for new lines and new logs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "service", nargs="?", metavar="SERVICE",
        help="one log: a program's name (replay, learner, viewer, router, actor-0, ...) or "
        "supervisord; default all of them, interleaved",
    )  # fmt: skip
    add_run_arg(parser)
    parser.add_argument("-f", "--follow", action="store_true", help="go on printing new lines")
    parser.add_argument(
        "-n", "--lines", type=int, metavar="N", help="only the last N lines (default all)"
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    config = resolve(args, *run_override(args))
    paths = RunPaths.of(config.run)
    files = log_files(paths)
    if not files:
        raise SystemExit(
            f"tfd logs: no logs of run {config.run.name!r} in {paths.dir} (started here with "
            "`tfd up` or `tfd join`? --run NAME, --set run.root_dir=DIR)"
        )
    if args.service is not None and args.service not in files:
        raise SystemExit(
            f"tfd logs: run {config.run.name!r} has no log of {args.service!r}; it has: "
            f"{', '.join(files)}"
        )
    chosen = {args.service: files[args.service]} if args.service else files
    if args.lines is not None and args.lines < 0:
        raise SystemExit("tfd logs: --lines must be >= 0")
    followers = {n: LogFollower(p) for n, p in chosen.items()}  # from the end as it is now
    one = args.service is not None
    out: Iterable[str] = (
        read_lines(chosen[args.service])
        if one
        else interleave({n: read_lines(p) for n, p in chosen.items()})
    )
    if args.lines is not None:
        out = deque(out, maxlen=args.lines)
    for line in out:
        print(line)
    sys.stdout.flush()
    if args.follow:
        follow(followers, one, None if one else paths.logs)
    return 0


def follow(followers: dict[str, LogFollower], one: bool, logs: Path | None) -> None:
    """Print what is appended, until Ctrl-C; with ``logs``, take in logs that appear there."""
    width = max(len(n) for n in followers)
    try:
        while True:
            if logs is not None and logs.is_dir():
                for path in sorted(logs.glob("*.log")):
                    followers.setdefault(path.stem, LogFollower(path, offset=0))
            for name, follower in followers.items():
                for line in follower.lines():
                    print(line if one else f"{name:<{width}} | {line}", flush=True)
            time.sleep(FOLLOW_S)
    except KeyboardInterrupt:
        return
