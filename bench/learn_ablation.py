"""``tfd bench learn --ablation``: what makes the smoke preset learn in fewer environment steps.

Each arm is the configuration (``--preset``/``--config``, then ``--set``) with a few knobs
changed, trained by the local trainer for the same env-step budget (``--steps``, 10,000 unless
given) from the same seeds, and tested with the same protocol (``--episodes`` from the fixed
test start poses) against the uniform-random policy on those same poses. The local trainer and
the learner service share the loss (:mod:`services.learner.update`) and the samplers
(:mod:`services.replay.sampler`), so what an arm shows holds for ``tfd up`` too.

The arms (:data:`ARMS`), each from :data:`BASE` (the knobs the arms vary, at the paper's
algorithm and the old smoke values: uniform, n = 1, 0.5 updates per env step, epsilon over
20,000 steps) plus its own settings: the paper's plain one-step double DQN, and
{uniform, prioritised} x {n = 1, n = 3}; then additions on top of the n = 3 arms: epsilon
annealed over 5,000 steps instead of 20,000 (the budget is 10,000 steps), and one update per
env step instead of 0.5 (twice the updates, so about twice the wall time). Every
arm runs with seed 0; the baseline and the best arm (most greedy successes; the fewer updates
breaks a tie) run again with each further seed (``--seeds``).

Each arm is its own ``tfd bench learn --steps N --json --no-random`` process, ``--jobs`` at a
time (default: one per two cores, at least one), with ``OMP_NUM_THREADS`` set so that the jobs
share the cores; its log and run record stay under ``<run.root_dir>/bench-learn-ablation/``.
The report is a table (one row per arm and seed) and one PNG of every arm's training curve
(successes in the last 100 training episodes against env steps; ``--out``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench import harness
from bench.learn_curves import TrainingCurve, plot_curves
from bench.learn_target import meets, ratio
from common.config import Config
from common.run_record import RunPaths
from services.evaluate import EvalResult

DEFAULT_STEPS = 10_000
FOLDER = "bench-learn-ablation"


@dataclass(frozen=True)
class Arm:
    name: str
    what: str
    sets: tuple[str, ...]


# Every arm starts from these (then its own sets): the knobs the arms vary, at the values of the
# paper's algorithm and of smoke before this ablation, so no arm depends on the preset's choice.
BASE = (
    "replay.sampler=uniform", "learner.n_step=1", "learner.updates_per_env_step=0.5",
    "exploration.epsilon_decay_steps=20000",
)  # fmt: skip
PRIO_N3 = ("replay.sampler=prioritized", "learner.n_step=3")
ARMS = (
    Arm("uniform-n1", "the paper: uniform replay, one-step returns", ()),
    Arm("uniform-n3", "uniform replay, 3-step returns", ("learner.n_step=3",)),
    Arm("prioritized-n1", "prioritised replay, one-step returns", ("replay.sampler=prioritized",)),
    Arm("prioritized-n3", "prioritised replay, 3-step returns", PRIO_N3),
    Arm(
        "prioritized-n3-eps5k",
        "prioritised, n = 3, epsilon annealed over 5,000 steps",
        (*PRIO_N3, "exploration.epsilon_decay_steps=5000"),
    ),
    Arm(
        "uniform-n3-eps5k",
        "uniform, n = 3, epsilon annealed over 5,000 steps",
        ("learner.n_step=3", "exploration.epsilon_decay_steps=5000"),
    ),
    Arm(
        "uniform-n3-upd1",
        "uniform, n = 3, one update per env step (twice the updates)",
        ("learner.n_step=3", "learner.updates_per_env_step=1.0"),
    ),
)


@dataclass(frozen=True)
class ArmRun:
    """One arm trained from one seed and tested: the child's figures and its training curve."""

    arm: Arm
    seed: int
    figures: dict[str, Any]  # the child's runs["local"]: env_steps, updates, greedy, ...
    curve: TrainingCurve

    @property
    def successes(self) -> int:
        return int(self.figures["greedy"]["successes"])

    @property
    def episodes(self) -> int:
        return int(self.figures["greedy"]["episodes"])

    def as_dict(self, random: EvalResult) -> dict[str, Any]:
        f = self.figures
        return {
            "arm": self.arm.name, "seed": self.seed, "sets": list(self.arm.sets),
            "env_steps": f["env_steps"], "updates": f["updates"],
            "train_seconds": f["train_seconds"], "updates_per_s": f["updates_per_s"],
            "greedy": f["greedy"], "ratio": ratio(self.successes, random.successes),
            "meets_target": meets(self.successes, self.episodes, random.successes),
            "curve": self.curve.points(),
        }  # fmt: skip


def say(msg: str) -> None:
    print(f"bench learn --ablation: {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Plan:
    """How the arms are run: the configuration flags every arm starts from, the budget, the test
    protocol's flags, the folder and the parallelism."""

    flags: list[str]  # --preset/--config/--set of the user's command
    steps: int
    seconds: float | None
    test_flags: list[str]  # --episodes, --epsilon
    root: Path
    jobs: int

    def argv(self, arm: Arm, seed: int) -> list[str]:
        sets = [
            f"run.name={arm.name}-s{seed}", f"run.root_dir={self.root}",
            f"learner.seed={seed}", f"world.seed={seed}", *BASE, *arm.sets,
        ]  # fmt: skip
        cap = ["--seconds", f"{self.seconds:g}"] if self.seconds is not None else []
        return harness.tfd_argv(
            "bench", "learn", "--steps", str(self.steps), *cap, *self.test_flags, "--no-random",
            "--json", *self.flags, *(arg for s in sets for arg in ("--set", s)),
        )  # fmt: skip

    def run_arm(self, arm: Arm, seed: int, base: Config) -> ArmRun:
        """Train and test ``arm`` from ``seed`` in a child process; its stderr in a log."""
        log = self.root / f"{arm.name}-s{seed}.log"
        env = {**os.environ, "OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // self.jobs))}
        say(f"{arm.name}, seed {seed}: started (log {log})")
        start = time.monotonic()
        with open(log, "wb") as err:
            out = subprocess.run(
                self.argv(arm, seed), stdout=subprocess.PIPE, stderr=err, env=env, check=False
            )
        if out.returncode != 0:
            why = f"exit {out.returncode}"
            raise RuntimeError(f"arm {arm.name}, seed {seed} failed ({why}): see {log}")
        figures = json.loads(out.stdout)["runs"]["local"]
        run = dataclasses.replace(base.run, name=f"{arm.name}-s{seed}", root_dir=str(self.root))
        curve = TrainingCurve.read(RunPaths.of(run).episodes)
        done = ArmRun(arm, seed, figures, curve)
        say(
            f"{arm.name}, seed {seed}: {done.successes}/{done.episodes} greedy successes after "
            f"{figures['env_steps']} env steps, {figures['updates']} updates "
            f"({time.monotonic() - start:.0f} s)"
        )
        return done


def best(runs: list[ArmRun]) -> Arm:
    """The arm with the most greedy successes from seed 0; fewer updates breaks a tie."""
    first = [r for r in runs if r.seed == 0]
    return max(first, key=lambda r: (r.successes, -int(r.figures["updates"]))).arm


@dataclass(frozen=True)
class Ablation:
    steps: int
    random: EvalResult
    runs: list[ArmRun]
    baseline: str  # the first arm run
    best: str
    curves_png: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps, "random": self.random.as_dict(), "baseline": self.baseline,
            "best": self.best, "runs": [r.as_dict(self.random) for r in self.runs],
            "curves_png": self.curves_png,
        }  # fmt: skip


def pick_arms(names: str | None) -> tuple[Arm, ...]:
    """The arms named (comma-separated; None: all of :data:`ARMS`), in :data:`ARMS` order.

    Raises:
        ValueError: a name that is not an arm's.
    """
    if names is None:
        return ARMS
    wanted = {n.strip() for n in names.split(",") if n.strip()}
    unknown = wanted - {a.name for a in ARMS}
    if unknown or not wanted:
        known = ", ".join(a.name for a in ARMS)
        raise ValueError(f"--arms: unknown {', '.join(sorted(unknown)) or '(none)'}; arms: {known}")
    return tuple(a for a in ARMS if a.name in wanted)


def measure(
    config: Config, plan: Plan, seeds: int, test_random: Callable[[], EvalResult], png: Path,
    arms: tuple[Arm, ...] = ARMS,
) -> Ablation:  # fmt: skip
    """Every arm of ``arms`` from seed 0 and the first arm (the baseline) from seeds 1 ..
    ``seeds`` - 1, the random policy meanwhile; then the best arm from those seeds too; the
    curves of seed 0 in ``png``."""
    plan.root.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(plan.jobs) as pool:
        firsts = [pool.submit(plan.run_arm, arm, 0, config) for arm in arms]
        # the baseline's further seeds need no winner: queued at once, they fill idle jobs
        baseline = [pool.submit(plan.run_arm, arms[0], s, config) for s in range(1, seeds)]
        say("testing the uniform-random policy")
        random = test_random()
        runs = [f.result() for f in firsts]
        winner = best(runs)
        more = [] if winner == arms[0] else [
            pool.submit(plan.run_arm, winner, s, config) for s in range(1, seeds)
        ]  # fmt: skip
        runs += [f.result() for f in baseline + more]
    curves = {f"{r.arm.name} ({r.successes}/{r.episodes})": r.curve for r in runs if r.seed == 0}
    title = f"{config.run.name}: {plan.steps} env steps per arm, seed 0 (greedy test successes)"
    plot_curves(curves, png, title)
    return Ablation(plan.steps, random, runs, arms[0].name, winner.name, str(png))


def format_report(result: Ablation) -> str:
    r = result.random
    lines = [
        f"{result.steps} env steps per arm; uniform-random policy: {r.successes} successes in "
        f"{r.episodes} test episodes",
        f"{'arm':28} {'seed':>4} {'greedy':>7} {'x random':>8} {'target':>7} {'updates':>8} "
        f"{'wall s':>7} {'updates/s':>9}",
    ]
    for run in result.runs:
        f = run.figures
        met = "met" if meets(run.successes, run.episodes, r.successes) else "missed"
        lines.append(
            f"{run.arm.name:28} {run.seed:4d} {run.successes:4d}/{run.episodes:<3d}"
            f"{ratio(run.successes, r.successes):8.2f} {met:>7} {f['updates']:8d} "
            f"{f['train_seconds']:7.0f} {f['updates_per_s']:9.2f}"
        )
    for name in dict.fromkeys((result.baseline, result.best)):
        got = [x.successes for x in result.runs if x.arm.name == name]
        lines.append(
            f"{name}: mean {sum(got) / len(got):.1f} greedy successes over {len(got)} seeds"
        )
    lines.append(f"best arm (seed 0): {result.best}")
    for arm in dict.fromkeys(r.arm for r in result.runs):
        lines.append(
            f"  {arm.name}: {arm.what}" + (f" ({', '.join(arm.sets)})" if arm.sets else "")
        )
    lines.append(f"training curves: {result.curves_png}")
    return "\n".join(lines)
