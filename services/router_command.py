"""``tfd router``: a Zenoh session in router mode on network.listen until SIGTERM or Ctrl-C;
every other service of the run connects to it.
"""

from __future__ import annotations

import argparse

from common.cliargs import add_config_args, resolve
from services import up


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = (
        f"With network.listen empty it listens on {up.ROUTER_ENDPOINT}, where the services "
        "look for it unless network.connect says otherwise."
    )
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    return up.router(resolve(args).network)
