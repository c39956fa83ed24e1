"""``tfd config``: inspect the configuration. ``tfd config show`` prints what
--preset/--config/--set resolve to, every key commented; ``tfd config presets`` lists the shipped
presets.
"""

from __future__ import annotations

import argparse
import sys

from common import config as cfgmod
from common.cliargs import add_config_args, resolve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = actions.add_parser(
        "show",
        help="print the resolved configuration as TOML, each key with its meaning",
        description="Print the configuration that --preset/--config/--set resolve to, as a TOML "
        "file you can edit and pass back with --config.",
    )
    show.add_argument("--no-comments", action="store_true", help="leave out the help comments")
    add_config_args(show)
    actions.add_parser(
        "presets",
        help="list the shipped presets",
        description="List the shipped presets, one a line: its name and the first line of its "
        "file (what it reproduces). Give one to any command as --preset NAME; "
        "`tfd config show --preset NAME` prints everything it sets.",
    )


def run(args: argparse.Namespace) -> int:
    if args.config_command == "show":
        sys.stdout.write(cfgmod.to_toml(resolve(args), comments=not args.no_comments))
        return 0
    names = cfgmod.preset_names()
    width = max(len(n) for n in names)
    for name in names:
        first = cfgmod.read_preset_text(name).splitlines()[0].lstrip("# ")
        print(f"{name:{width}}  {first}")
    return 0
