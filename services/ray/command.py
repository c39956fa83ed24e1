"""``tfd ray up|scale|down``: a whole run on a Ray cluster, each service a named, detached Ray
actor (``tfd/<run>/<service>``) that owns the real ``tfd <service>`` process; Ray restarts a
service that dies. Needs the ``ray`` extra (``pip install -e '.[ray]'``) and a node of the
cluster with the run-folder resource (``ray.run_folder_resource``); see docs/operations.md,
"On a Ray cluster". ``tfd status`` works as under ``tfd up``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from common.cliargs import add_config_args, add_run_arg, resolve, run_override


def _cluster_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--address", default="auto", metavar="HOST:PORT",
        help="the Ray cluster's GCS, e.g. HEAD:6379; default auto: RAY_ADDRESS (set for a "
        "`ray job submit` entrypoint) or this node's cluster. Ray's token: RAY_AUTH_MODE=token "
        "and ~/.ray/auth_token or RAY_AUTH_TOKEN_PATH, as for `ray start`",
    )  # fmt: skip
    parser.add_argument(
        "--node-ip-address",
        metavar="ADDRESS",
        help="this node's address in the cluster, where Ray cannot find it by itself",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="ray_command", metavar="COMMAND", required=True)
    up = sub.add_parser("up", help="start the run's services (see docs/operations.md)")
    _cluster_args(up)
    add_run_arg(up)
    up.add_argument("--actors", type=int, default=2, help="actors to run (default 2)")
    up.add_argument(
        "--wait", action="store_true",
        help="stay until SIGTERM or Ctrl-C, then stop the run as `tfd ray down` does (for a "
        "`ray job submit` entrypoint or a KubeRay RayJob: the job lasts as long as the run)",
    )  # fmt: skip
    add_config_args(up)
    up.set_defaults(handler=run_up)
    scale = sub.add_parser("scale", help="start or stop actors of a run that is up")
    _cluster_args(scale)
    scale.add_argument("--run", required=True, metavar="NAME", help="the run's name")
    scale.add_argument("--actors", type=int, required=True, help="actors to run from now on")
    scale.set_defaults(handler=run_scale)
    down = sub.add_parser("down", help="stop every service of a run with SIGTERM")
    _cluster_args(down)
    down.add_argument("--run", required=True, metavar="NAME", help="the run's name")
    down.set_defaults(handler=run_down)


def _driver(args: argparse.Namespace) -> Any:
    """:mod:`services.ray.driver`, joined to the cluster; exit 2 naming the extra without Ray."""
    try:
        from services.ray import driver
    except ImportError as exc:
        raise SystemExit(f"tfd ray: Ray is not installed ({exc}); pip install -e '.[ray]'") from exc
    driver.connect(args.address, args.node_ip_address)
    return driver


def _say(args: argparse.Namespace, what: str, result: dict[str, Any]) -> None:
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
        return
    print(f"tfd ray {what}:", file=sys.stderr)
    for key, value in result.items():
        print(f"  {key}: {json.dumps(value, sort_keys=True)}", file=sys.stderr)


def run_up(args: argparse.Namespace) -> int:
    if args.actors < 0:
        raise SystemExit("tfd ray up: --actors must be >= 0")
    extra = run_override(args)
    if not any(item.strip().startswith("actor.actors=") for item in args.overrides):
        extra.append(f"actor.actors={max(args.actors, 1)}")  # the Ape-X ladder's rungs
    config = resolve(args, *extra)
    driver = _driver(args)
    result = driver.up(config, args.actors)
    _say(args, "up", result)
    if not args.wait:
        return 0
    try:
        while True:
            time.sleep(1.0)
    except (KeyboardInterrupt, SystemExit):  # SIGTERM is a SystemExit (services.cli)
        _say(args, "down", driver.down(config.run.name))
    return 0


def run_scale(args: argparse.Namespace) -> int:
    if args.actors < 0:
        raise SystemExit("tfd ray scale: --actors must be >= 0")
    _say(args, "scale", _driver(args).scale(args.run, args.actors))
    return 0


def run_down(args: argparse.Namespace) -> int:
    _say(args, "down", _driver(args).down(args.run))
    return 0
