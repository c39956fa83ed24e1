"""The ``tfd`` command: one entry point for every tool and service of tfdueling.

This module is the table of commands and nothing else. Each command is a module beside the code
it runs, with its own options (``add_arguments``) and its ``run``; only the module of the command
that runs, or prints its help, is imported (:mod:`common.cliargs`).
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from types import FrameType

from common.cliargs import add_commands, commands_table
from common.config import ConfigError

# name, the module that owns it (add_arguments, run), its line in `tfd --help`
COMMANDS = commands_table("""
preview  services.actor.preview_command  render one PNG sheet of the world and of each robot's
                                         network inputs
config   services.config_command   show the resolved configuration or the presets
up       services.up_command       start the whole system under supervisord (Ctrl-C stops it
                                   cleanly)
join     services.join_command     add this host's actors to a run that is up elsewhere
ray      services.ray.command      the whole run on a Ray cluster: tfd ray up, scale, down
router   services.router_command   a Zenoh router that every service connects to
auth     services.auth_command     TLS, a password per role and access control, for several hosts
status   services.status_command   who is alive in a run and each service's figures
slurm    services.slurm.command    a run as one Slurm batch job: a GPU learner, actors across nodes
logs     services.logs_command     a run's service logs, one or all interleaved (-f follows)
replay   services.replay.command   the replay service: stores experience, answers sample queries
                                   over Zenoh
actor    services.actor.command    an actor service: its simulators sending experience to the replay
learner  services.learner.command  the learner service: trains on batches from the replay,
                                   publishes weights
viewer   services.viewer.command   the live view: the run's telemetry drawn in Rerun's web viewer
train    services.train_command    train; --local runs all of Algorithm 1 in this one process
eval     services.eval_command     the paper's test protocol on a checkpoint
report   services.report.command   Table 1 and Fig. 6-8 of the paper from run records and tfd eval
                                   --json files
bench    bench.command             benchmarks that report a ratio against a baseline
""")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tfd",
        description="tfdueling: multi-robot coordination from images with TFDueling "
        "(Wang & Deng), run as a distributed actor-learner system.",
        epilog="Run `tfd COMMAND --help` for the options of each command.",
    )
    add_commands(parser, COMMANDS, dest="command", metavar="COMMAND")
    return parser


def _exit_on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # SIGTERM unwinds like Ctrl-C (a command's clean-up runs: a bench stops the services it
    # started); services install their own handler for their clean stop
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        return int(args.handler(args))
    except ConfigError as exc:
        print(f"tfd: config error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
