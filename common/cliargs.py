"""What every ``tfd`` command shares: the configuration flags and their resolution, logging to
stderr, and tables of sub-commands whose options load with their module.

A command is a module with ``add_arguments(parser)`` and ``run(args) -> int``; its docstring is
the description its ``--help`` prints. A table names the module, with the line shown in the
parent's list of commands::

    COMMANDS = commands_table('''
    replay  services.replay.command  the replay service: stores experience, answers sample
                                     queries over Zenoh
    ''')
    add_commands(parser, COMMANDS, dest="command", metavar="COMMAND")

Only the module of the command that runs (or prints its help) is imported, so a command that
needs no torch, PyBullet or Zenoh (``tfd config show``) does not wait for them.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import logging
import signal
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from common import config as cfgmod
from common.config import Config

CONFIG_HELP = (
    "Configuration precedence: defaults < --preset NAME or --config FILE "
    "< --set section.key=value. `tfd config show` prints every key with its meaning."
)


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """The ``--preset``/``--config``/``--set`` group; :func:`resolve` reads it."""
    group = parser.add_argument_group("configuration", CONFIG_HELP)
    src = group.add_mutually_exclusive_group()
    src.add_argument(
        "--preset",
        metavar="NAME",
        help=f"a shipped preset: {', '.join(cfgmod.preset_names())}",
    )
    src.add_argument("--config", metavar="FILE", type=Path, help="a TOML file of overrides")
    group.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        dest="overrides",
        help="override one key, e.g. --set world.num_robots=3 (repeatable)",
    )
    group.add_argument(
        "--insecure",
        action="append_const",
        const="network.insecure=true",
        dest="overrides",
        help="allow listening beyond loopback without TLS and authentication (the same as "
        "--set network.insecure=true; a warning names the open port)",
    )


def resolve(args: argparse.Namespace, *extra: str) -> Config:
    """The configuration the flags say, with ``extra`` overrides (``section.key=value``) last."""
    return cfgmod.load(args.preset, args.config, [*args.overrides, *extra])


def config_given(args: argparse.Namespace) -> bool:
    """Whether any of ``--preset``/``--config``/``--set`` was given."""
    return bool(args.preset or args.config or args.overrides)


def config_flags(args: argparse.Namespace) -> list[str]:
    """The same configuration flags again, for a ``tfd`` child process."""
    flags = ["--preset", args.preset] if args.preset else []
    flags += ["--config", str(args.config)] if args.config else []
    for item in args.overrides:
        flags += ["--set", item]
    return flags


def add_run_arg(parser: argparse.ArgumentParser) -> None:
    """``--run NAME``; :func:`run_override` turns it into a ``run.name`` override."""
    parser.add_argument("--run", metavar="NAME", help="run name (default: the config's run.name)")


def add_quiet_arg(parser: argparse.ArgumentParser) -> None:
    """``--quiet``: no progress line on the console (``tfd up``, ``tfd join``)."""
    parser.add_argument(
        "--quiet", action="store_true",
        help="no progress line (exits, restarts and the stop are still said)",
    )  # fmt: skip


def run_override(args: argparse.Namespace) -> list[str]:
    return [f"run.name={args.run}"] if args.run else []


def add_test_protocol_args(parser: argparse.ArgumentParser) -> None:
    """``--episodes`` and ``--epsilon`` of the paper's test protocol (``tfd eval``, ``tfd bench
    learn``); :func:`eval_epsilon` reads the second."""
    parser.add_argument("--episodes", type=int, default=100, help="test episodes (default 100)")
    parser.add_argument(
        "--epsilon", type=float,
        help="exploration of the test episodes (default: the config's exploration.eval_epsilon)",
    )  # fmt: skip


def eval_epsilon(args: argparse.Namespace, config: Config) -> float:
    """The test episodes' epsilon: ``--epsilon``, else the config's
    ``exploration.eval_epsilon``."""
    return config.exploration.eval_epsilon if args.epsilon is None else float(args.epsilon)


def log_to_stderr() -> None:
    """A service's log lines, on stderr (its stdout stays for results); SIGUSR1 writes every
    thread's stack there too (``kill -USR1 PID``: where a service that stopped answering hangs)."""
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    stacks_on_sigusr1()


def stacks_on_sigusr1() -> None:
    """SIGUSR1 writes every thread's stack to stderr, and the process goes on."""
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)


class ParagraphFormatter(argparse.HelpFormatter):
    """Fills each paragraph of a description on its own, and each ``- `` item of a list."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out: list[str] = []
        for paragraph in textwrap.dedent(text).strip().split("\n\n"):
            if paragraph.startswith("- "):
                items = ["- " + " ".join(i.split()) for i in paragraph[2:].split("\n- ")]
                hang = indent + "  "
                out += [_fill(i, width, indent, hang) for i in items]
            else:
                out.append(_fill(" ".join(paragraph.split()), width, indent, indent))
            out.append("")
        return "\n".join(out[:-1])


def _fill(text: str, width: int, first: str, rest: str) -> str:
    return textwrap.fill(
        text, width, initial_indent=first, subsequent_indent=rest, break_on_hyphens=False
    )


def describe(doc: str | None) -> str:
    """A module docstring as a ``--help`` description: ``code`` spans lose one backtick."""
    return (doc or "").replace("``", "`")


class Command(NamedTuple):
    name: str
    help: str  # its line in the parent's list of commands
    module: str  # owns add_arguments(parser) and run(args) -> int


def commands_table(text: str) -> tuple[Command, ...]:
    """Commands from a text table of ``NAME MODULE HELP`` lines; an indented line goes on with
    the help of the line above it."""
    rows: list[list[str]] = []
    for line in text.strip("\n").splitlines():
        if line[:1].isspace():
            rows[-1][2] += " " + line.strip()
        else:
            rows.append(line.split(maxsplit=2))
    return tuple(Command(name, text, module) for name, module, text in rows)


class CommandParser(argparse.ArgumentParser):
    """A command's parser: its module is imported and adds its options when it is first used."""

    def __init__(self, *args: Any, module: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", ParagraphFormatter)
        super().__init__(*args, **kwargs)
        self._module = module

    def load(self) -> None:
        """Import the command's module (once): its docstring, its options, its ``run``."""
        if self._module is None:
            return
        module = importlib.import_module(self._module)
        self._module = None
        self.description = describe(module.__doc__)
        module.add_arguments(self)
        if hasattr(module, "run"):  # a group of sub-commands has none of its own
            self.set_defaults(handler=module.run)  # not `run`: that is --run NAME's

    def parse_known_args(  # type: ignore[override]  # one signature for typeshed's overloads
        self, args: Sequence[str] | None = None, namespace: Any = None
    ) -> tuple[Any, list[str]]:
        self.load()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self.load()
        return super().format_help()


def add_commands(
    parser: argparse.ArgumentParser, commands: Sequence[Command], dest: str, metavar: str
) -> None:
    """One sub-command of ``parser`` per entry; ``args.handler`` is the chosen one's ``run``."""
    sub = parser.add_subparsers(
        dest=dest, metavar=metavar, required=True, parser_class=CommandParser
    )
    for command in commands:
        sub.add_parser(command.name, help=command.help, module=command.module)
