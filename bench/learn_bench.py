"""``tfd bench learn``: evidence that the system learns. Train a preset (``smoke`` unless
--preset/--config say otherwise) with the local trainer for a budget of environment steps
(--steps; with neither flag 20,000) or of wall-clock time (--seconds alone; with --steps, a
cap), then run the test protocol
(--episodes, at exploration.eval_epsilon unless --epsilon) for the trained network and for the
uniform-random policy on the same start poses. Target: greedy successes >= 3x random's and
>= 20 %.

With --services (which needs an env-step budget) the same experiment also runs through the real
services, ``tfd up --actors 1`` without the viewer, for the same number of environment steps, and
the two
are reported side by side: test successes, updates and wall time, the training curves overlaid in
one PNG (--out), the learner's policy lag and the delivery figures of the actor and the replay.
Target: the services' greedy successes within 1.5x of the local trainer's (ratio >= 1 / 1.5),
each >= 3x random's and >= 20 %. --no-local skips the local trainer.

With --state the state-based floor (:mod:`bench.learn_state`) trains instead of the pixel agent,
with the same budget and test, and is reported in the local trainer's place. --ablation runs
the arms of :mod:`bench.learn_ablation` (its flags and report: :mod:`bench.learn_ablation_cli`).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench import harness, learn_ablation, learn_ablation_cli, learn_services, learn_state
from bench.learn_curves import TrainingCurve, plot_curves
from bench.learn_target import MIN_RATE, RANDOM_FACTOR, TestProtocol, meets, ratio
from common import cliargs
from common import config as cfgmod
from common.config import Config
from common.run_record import RunPaths
from services.evaluate import EvalResult, evaluate, load_policy
from services.local import Trainer

DEFAULT_STEPS = 20_000  # the budget when neither --steps nor --seconds is given
SERVICES_WITHIN = 1.5  # the services' greedy successes within 1.5x of the local trainer's


@dataclass(frozen=True)
class TrainedRun:
    """One way of training the network: what it spent, its test result, its curve."""

    train_seconds: float
    env_steps: int
    updates: int
    greedy: EvalResult
    curve: TrainingCurve
    figures: dict[str, Any] = field(default_factory=dict)  # the services': lag, delivery

    @property
    def updates_per_s(self) -> float:
        return self.updates / max(self.train_seconds, 1e-9)

    def meets(self, random: EvalResult) -> bool:
        """Greedy successes >= 3x random's and >= 20 % of the test episodes."""
        return meets(self.greedy.successes, self.greedy.episodes, random.successes)

    def as_dict(self, random: EvalResult | None) -> dict[str, Any]:
        """``random=None`` (not tested): no ratio and no verdict."""
        return {
            "train_seconds": round(self.train_seconds, 1), "env_steps": self.env_steps,
            "updates": self.updates, "updates_per_s": round(self.updates_per_s, 3),
            "episodes": self.curve.episodes, "greedy": self.greedy.as_dict(),
            "ratio": ratio(self.greedy.successes, random.successes) if random else None,
            "meets_target": self.meets(random) if random else None,
            "curve": self.curve.points(),
            **{k: None if isinstance(v, float) and math.isnan(v) else v  # JSON: null, not NaN
               for k, v in self.figures.items()},
        }  # fmt: skip


@dataclass(frozen=True)
class LearnBench:
    steps: int | None  # the env-step budget of each run
    seconds: float | None  # the wall-clock cap of each run
    random: EvalResult | None  # None: not tested (--no-random)
    runs: dict[str, TrainedRun]  # "local", "services"
    curves_png: str | None = None

    def services_vs_local(self) -> float | None:
        if "local" not in self.runs or "services" not in self.runs:
            return None
        return ratio(self.runs["services"].greedy.successes, self.runs["local"].greedy.successes)

    def as_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps, "seconds": self.seconds,
            "random": self.random.as_dict() if self.random else None,
            "runs": {name: r.as_dict(self.random) for name, r in self.runs.items()},
            "services_vs_local": self.services_vs_local(), "curves_png": self.curves_png,
        }  # fmt: skip


def say(msg: str) -> None:
    print(f"bench learn: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Budget:
    """What each training run may spend: env steps, wall-clock seconds (None: no limit)."""

    steps: int | None
    seconds: float | None


def train_local(config: Config, budget: Budget, protocol: TestProtocol) -> TrainedRun:
    """The local trainer from scratch for the budget, then its online network tested."""
    trainer = Trainer(config, fresh=True)
    counters = trainer.run(max_env_steps=budget.steps, max_seconds=budget.seconds)
    say(f"local: {counters.global_step} env steps in {counters.elapsed_s:.0f} s; testing")
    greedy = protocol.test(trainer.learner.online.eval(), config)
    curve = TrainingCurve.read(trainer.record.paths.episodes)
    return TrainedRun(
        counters.elapsed_s, counters.global_step, trainer.learner.updates, greedy, curve
    )


def train_state(config: Config, budget: Budget, protocol: TestProtocol) -> TrainedRun:
    """The state-based floor (:mod:`bench.learn_state`) from scratch for the budget, then
    tested with the same protocol."""
    trainer = learn_state.StateTrainer(config)
    steps, seconds = trainer.run(budget.steps, budget.seconds)
    say(f"state: {steps} env steps in {seconds:.0f} s; testing")
    net = trainer.learner.online.eval()
    greedy = evaluate(
        None, config.world, config.reward, protocol.episodes, protocol.epsilon,
        make_policy=lambda env, rng: learn_state.StatePolicy(env, net, rng),
    )  # fmt: skip
    curve = TrainingCurve.read(trainer.record.paths.episodes)
    return TrainedRun(seconds, steps, trainer.learner.updates, greedy, curve)


def train_services(
    flags: list[str], root: Path, budget: Budget, protocol: TestProtocol
) -> TrainedRun:
    """The same experiment through ``tfd up``, then its learner's checkpoint tested."""
    run = learn_services.train(flags, root, budget.steps, budget.seconds)
    say(f"services: {run.env_steps} env steps in {run.train_seconds:.0f} s; testing")
    net, saved = load_policy(run.paths.checkpoint)
    greedy = protocol.test(net, saved)
    curve = TrainingCurve.read(run.paths.episodes)
    return TrainedRun(run.train_seconds, run.env_steps, run.updates, greedy, curve, run.figures())


def measure(
    config: Config,
    flags: list[str],
    budget: Budget,
    protocol: TestProtocol,
    sides: tuple[str, ...] = ("local",),
    png: Path | None = None,
    test_random: bool = True,
) -> LearnBench:
    """Train and test each of ``sides`` ("local", "services"; ``flags`` are the configuration
    flags the services start with), test the random policy (unless not ``test_random``), and
    overlay the curves in ``png``."""
    runs: dict[str, TrainedRun] = {}
    if "local" in sides:
        runs["local"] = train_local(config, budget, protocol)
    if "state" in sides:  # the floor, reported in the local trainer's place
        runs["local"] = train_state(config, budget, protocol)
    if "services" in sides:
        runs["services"] = train_services(flags, Path(config.run.root_dir), budget, protocol)
    random = None
    if test_random:
        say("testing the uniform-random policy")
        random = protocol.test(None, config)
    if png is not None:
        curves = {LABELS[name]: r.curve for name, r in runs.items()}
        plot_curves(curves, png, f"{config.run.name}: {_budget_text(budget)}")
    return LearnBench(budget.steps, budget.seconds, random, runs, str(png) if png else None)


LABELS = {"local": "local trainer", "services": "services (tfd up, 1 actor)"}


def _budget_text(budget: Budget) -> str:
    steps = f"{budget.steps} env steps" if budget.steps is not None else "no env-step limit"
    cap = f"at most {budget.seconds:g} s" if budget.seconds is not None else "no time cap"
    return f"{steps}, {cap}"


def _num(x: float, digits: int = 1) -> str:
    return "n/a" if math.isnan(x) else f"{x:.{digits}f}"  # NaN: not measured


def _run_lines(name: str, r: TrainedRun, random: EvalResult | None) -> list[str]:
    g = r.greedy
    versus = (
        f"ratio to random {ratio(g.successes, random.successes):.2f} (target >= "
        f"{RANDOM_FACTOR:g} and >= {100 * MIN_RATE:.0f} %: "
        f"{'met' if r.meets(random) else 'missed'})"
        if random is not None
        else "random not tested"
    )
    lines = [
        f"{LABELS[name]}: {r.env_steps} env steps, {r.updates} updates in {r.train_seconds:.1f} s "
        f"({r.updates_per_s:.2f} updates/s on this host), {r.curve.episodes} training episodes",
        "  learning curve (time s, env step, successes in the last 100 training episodes):",
        *(f"    {t:8.0f} {s:8d} {n:4d}" for t, s, n in r.curve.points()),
        f"  test, {g.episodes} episodes: greedy {g.successes} successes "
        f"({100 * g.successes / max(g.episodes, 1):.0f} %), {versus}",
    ]
    f = r.figures
    if f:
        lines.append(
            f"  policy lag at the learner: p95 {_num(f['lag_versions_p95'])} versions, "
            f"{_num(f['lag_s_p95'])} s (mean {_num(f['lag_versions_mean'])} versions, "
            f"{_num(f['lag_s_mean'])} s)"
        )
        lines.append(
            f"  delivery: actor resends {f['actor_resends']}, duplicates "
            f"{f['actor_duplicates']}, dropped {f['actor_dropped']}; replay duplicates "
            f"{f['replay_duplicates']}"
        )
    return lines


def format_report(result: LearnBench) -> str:
    r = result.random
    lines = [f"budget of each training run: {_budget_text(Budget(result.steps, result.seconds))}"]
    for name, run in result.runs.items():
        lines += _run_lines(name, run, r)
    if r is not None:
        lines.append(
            f"uniform-random policy: {r.successes} successes in {r.episodes} test episodes"
        )
    versus = result.services_vs_local()
    if versus is not None:
        met = versus >= 1 / SERVICES_WITHIN
        lines.append(
            f"services / local greedy successes: {versus:.2f} (target >= {1 / SERVICES_WITHIN:.2f}"
            f", within {SERVICES_WITHIN:g}x: {'met' if met else 'missed'})"
        )
    if result.curves_png:
        lines.append(f"training curves: {result.curves_png}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--steps", type=int, metavar="N",
        help=f"env steps of each training run (default {DEFAULT_STEPS} unless --seconds is "
        f"given alone; with --ablation {learn_ablation.DEFAULT_STEPS})",
    )  # fmt: skip
    parser.add_argument(
        "--seconds", type=float, metavar="S",
        help="wall-clock cap of each training run (none by default); alone, the only budget",
    )  # fmt: skip
    parser.add_argument(
        "--services", action="store_true",
        help="also train through the real services (tfd up, 1 actor, no viewer) for the same "
        "--steps, and compare",
    )  # fmt: skip
    parser.add_argument(
        "--no-local", action="store_true", help="with --services: skip the local trainer"
    )
    parser.add_argument(
        "--out", type=Path, metavar="FILE.png",
        help="the training curves overlaid (default with --services: "
        "<run.root_dir>/bench-learn/curves.png)",
    )  # fmt: skip
    parser.add_argument(
        "--state", action="store_true",
        help="train the state-based floor instead (the true state into a small MLP, the same "
        "DQN; local only)",
    )  # fmt: skip
    learn_ablation_cli.add_arguments(parser)
    parser.add_argument(
        "--no-random", action="store_true", help="do not test the uniform-random policy"
    )
    cliargs.add_test_protocol_args(parser)
    harness.add_json_args(parser)
    cliargs.add_config_args(parser)


def config_flags(args: argparse.Namespace) -> list[str]:
    """The configuration flags for the services: the same as the local trainer's (``smoke``
    unless --preset or --config names another)."""
    smoke = [] if args.preset or args.config else ["--preset", "smoke"]
    return [*smoke, *cliargs.config_flags(args)]


def budget_of(args: argparse.Namespace) -> Budget:
    """--steps, capped by --seconds; with neither, ``DEFAULT_STEPS``."""
    if args.steps is None and args.seconds is None:
        return Budget(DEFAULT_STEPS, None)
    return Budget(args.steps, args.seconds)


def run(args: argparse.Namespace) -> int:
    if (args.services and budget_of(args).steps is None) or (args.no_local and not args.services):
        print("tfd bench learn: --services needs an env-step budget (not --seconds alone), "
              "--no-local needs --services", file=sys.stderr)  # fmt: skip
        return 2
    if args.state and (args.services or args.ablation):
        print("tfd bench learn: --state trains the floor locally: not with --services or "
              "--ablation (whose arm state-mlp runs it)", file=sys.stderr)  # fmt: skip
        return 2
    if (why := learn_ablation_cli.refused(args)) is not None:
        print(f"tfd bench learn: {why}", file=sys.stderr)
        return 2
    preset = args.preset or (None if args.config else "smoke")
    config = cfgmod.load(preset, args.config, ["run.name=bench-learn", *args.overrides])
    eps = cliargs.eval_epsilon(args, config)
    if args.ablation:
        return learn_ablation_cli.run(
            args, config, TestProtocol(args.episodes, eps), config_flags(args)
        )
    sides = (
        ("services",) if args.no_local else ("local", "services") if args.services
        else ("state",) if args.state else ("local",)
    )  # fmt: skip
    png = args.out or (RunPaths.of(config.run).dir / "curves.png" if args.services else None)
    result = measure(
        config, config_flags(args), budget_of(args), TestProtocol(args.episodes, eps), sides, png,
        test_random=not args.no_random,
    )  # fmt: skip
    harness.print_result(result, args, format_report)
    return 0
