"""``tfd bench``: benchmarks. Each measures the system and, in the same run, a baseline on the same
machine, and reports the ratio: shared machines are noisy, ratios much less so. ``tfd bench docs``
turns the results kept in bench/results/ into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse

from common.cliargs import add_commands, commands_table

# name, the module that owns it (add_arguments, run), its line in `tfd bench --help`
BENCHES = commands_table("""
env      bench.env_bench      environment steps/s vs the bare PyBullet render+step loop
learner  bench.learner_bench  updates/s per variant; full local training step vs bare update
replay   bench.replay_bench   replay memory per transition, Zenoh insert/sample rates, snapshot
                              times
e2e      bench.e2e_bench      actors, learner and weights through the real services vs their parts
viewer   bench.viewer_bench   the live view under a flood of telemetry: actor publish cost, viewer
                              memory
learn    bench.learn_bench    train the smoke preset for N env steps (with --services through
                              tfd up too), then test it against random
docs     bench.docs           docs/benchmarks.md from the results kept in bench/results/
""")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_commands(parser, BENCHES, dest="bench_command", metavar="BENCH")
