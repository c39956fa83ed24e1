"""``tfd bench learn --ablation``: what makes the smoke preset learn in fewer environment steps.

Each arm is the configuration (``--preset``/``--config``, then ``--set``) with a few knobs
changed, trained by the local trainer for the same env-step budget (``--steps``, 5,000 unless
given) from the same seeds (``learner.seed`` = ``world.seed`` = 0, 1, ...), and tested with the
same protocol (``--episodes`` from the fixed test start poses) against the uniform-random policy
on those same poses. The local trainer and the learner service share the update
(:mod:`services.learner.update`) and the samplers (:mod:`services.replay.sampler`), so what an
arm shows holds for ``tfd up`` too.

The arms (:data:`ARMS`) start from smoke as it was before these additions (:data:`BEFORE`: every
knob they vary is named, so they hold whatever the preset's defaults become) and add random-shift
augmentation, a soft target, replay ratios of 2 and 4 updates per env step, shrink-and-perturb
resets, and the state-based floor (:mod:`bench.learn_state`). The earlier ablation's arms
(:data:`EARLIER`) run by name (``--arms``).

Seeds (:class:`Seeds`): every arm from ``--seeds-rest`` seeds (default 3), the baseline (the first
arm) and the best (the highest IQM of greedy successes over those seeds) from ``--seeds`` (default
5). Per arm it reports the interquartile mean of the greedy successes with its 95 % bootstrap
interval, and the env steps at which the rolling training successes first reach 20 % and 80 %
(:mod:`bench.learn_stats`); the replay ratio in updates per env step and per stored transition; a
Markdown table, one PNG of every arm's IQM curve with its band, and a JSON file of everything with
where it came from (commit, host, CPU flags, date: :func:`bench.harness.run_meta`), the last three
in ``--save`` (default ``<run.root_dir>/bench-learn-ablation/``).

Each arm is its own ``tfd bench learn --steps N --json --no-random`` process, ``--jobs`` at a
time (default: one per two cores, at least one), with ``OMP_NUM_THREADS`` set so that the jobs
share the cores; its log and run record stay under ``<run.root_dir>/bench-learn-ablation/``.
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
from bench.learn_arms import ARMS, EARLIER, Arm
from bench.learn_curves import TrainingCurve
from bench.learn_stats import iqm, plot_bands, summary
from bench.learn_target import meets, ratio
from common.config import Config
from common.run_record import RunPaths
from services.evaluate import EvalResult

DEFAULT_STEPS = 5_000
FOLDER = "bench-learn-ablation"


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

    def as_dict(self, random: EvalResult, robots: int) -> dict[str, Any]:
        """The figures, with the replay ratio both ways: updates per env step (all robots moving
        once) and per stored transition (one per robot and env step)."""
        f = self.figures
        steps = max(int(f["env_steps"]), 1)
        return {
            "arm": self.arm.name, "seed": self.seed, "sets": list(self.arm.sets),
            "state": self.arm.state, "env_steps": f["env_steps"], "updates": f["updates"],
            "updates_per_env_step": round(f["updates"] / steps, 4),
            "updates_per_transition": round(f["updates"] / (steps * robots), 4),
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
    reuse: bool = False  # take an arm's figures kept by an earlier run of the same command

    def argv(self, arm: Arm, seed: int) -> list[str]:
        sets = [
            f"run.name={arm.name}-s{seed}", f"run.root_dir={self.root}",
            f"learner.seed={seed}", f"world.seed={seed}", *arm.sets,
        ]  # fmt: skip
        cap = ["--seconds", f"{self.seconds:g}"] if self.seconds is not None else []
        return harness.tfd_argv(
            "bench", "learn", "--steps", str(self.steps), *cap, *self.test_flags, "--no-random",
            *(["--state"] if arm.state else []), "--json", *self.flags,
            *(arg for s in sets for arg in ("--set", s)),
        )  # fmt: skip

    def run_arm(self, arm: Arm, seed: int, base: Config) -> ArmRun:
        """Train and test ``arm`` from ``seed`` in a child process (its stderr in a log), and
        keep its figures with the command that made them in ``<arm>-s<seed>.json``; with
        :attr:`reuse`, figures kept there by the very same command are taken instead."""
        log = self.root / f"{arm.name}-s{seed}.log"
        kept = self.root / f"{arm.name}-s{seed}.json"
        argv = self.argv(arm, seed)
        start = time.monotonic()
        old = json.loads(kept.read_text()) if self.reuse and kept.exists() else {}
        if old.get("argv") == argv[1:]:  # the interpreter's path may differ
            say(f"{arm.name}, seed {seed}: the figures of {kept}")
            figures = old["figures"]
        else:
            figures = self._train(arm, seed, argv, log)
            kept.write_text(json.dumps({"argv": argv[1:], "figures": figures}) + "\n")
        run = dataclasses.replace(base.run, name=f"{arm.name}-s{seed}", root_dir=str(self.root))
        curve = TrainingCurve.read(RunPaths.of(run).episodes)
        done = ArmRun(arm, seed, figures, curve)
        say(
            f"{arm.name}, seed {seed}: {done.successes}/{done.episodes} greedy successes after "
            f"{figures['env_steps']} env steps, {figures['updates']} updates "
            f"({time.monotonic() - start:.0f} s)"
        )
        return done

    def _train(self, arm: Arm, seed: int, argv: list[str], log: Path) -> dict[str, Any]:
        env = {**os.environ, "OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // self.jobs))}
        say(f"{arm.name}, seed {seed}: started (log {log})")
        with open(log, "wb") as err:
            out = subprocess.run(argv, stdout=subprocess.PIPE, stderr=err, env=env, check=False)
        if out.returncode != 0:
            why = f"exit {out.returncode}"
            raise RuntimeError(f"arm {arm.name}, seed {seed} failed ({why}): see {log}")
        figures: dict[str, Any] = json.loads(out.stdout)["runs"]["local"]
        return figures


def of_arm(runs: list[ArmRun], arm: Arm) -> list[ArmRun]:
    return sorted((r for r in runs if r.arm == arm), key=lambda r: r.seed)


def best(runs: list[ArmRun], seeds: int | None = None) -> Arm:
    """The pixel arm with the highest IQM of greedy successes over seeds 0 .. ``seeds`` - 1
    (None: all it has), the seeds every arm ran, so the baseline's extra seeds do not weigh;
    fewer updates breaks a tie (the state floor is the anchor, never the winner)."""
    arms = [a for a in dict.fromkeys(r.arm for r in runs) if not a.state] or [runs[0].arm]

    def key(arm: Arm) -> tuple[float, int]:
        mine = [r for r in of_arm(runs, arm) if seeds is None or r.seed < seeds]
        return iqm([r.successes for r in mine]), -sum(int(r.figures["updates"]) for r in mine)

    return max(arms, key=key)


@dataclass(frozen=True)
class Ablation:
    steps: int
    robots: int
    random: EvalResult
    runs: list[ArmRun]
    baseline: str  # the first arm
    best: str
    curves_png: str
    meta: dict[str, object]  # where the figures come from: commit, host, CPU flags, date, command

    def summaries(self) -> dict[str, dict[str, object]]:
        """Per arm, over its seeds: :func:`bench.learn_stats.summary` and the replay ratio."""
        out = {}
        for arm in dict.fromkeys(r.arm for r in self.runs):
            mine = of_arm(self.runs, arm)
            figures = summary([r.successes for r in mine], [r.curve for r in mine])
            ups = [r.as_dict(self.random, self.robots) for r in mine]
            figures["updates_per_env_step"] = ups[0]["updates_per_env_step"]
            figures["updates_per_transition"] = ups[0]["updates_per_transition"]
            out[arm.name] = {"what": arm.what, **figures}
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "meta": self.meta, "steps": self.steps, "robots": self.robots,
            "random": self.random.as_dict(), "baseline": self.baseline, "best": self.best,
            "arms": self.summaries(),
            "runs": [r.as_dict(self.random, self.robots) for r in self.runs],
            "curves_png": self.curves_png,
        }  # fmt: skip


def pick_arms(names: str | None) -> tuple[Arm, ...]:
    """The arms named (comma-separated, in that order, the first the baseline; None: all of
    :data:`ARMS`), from :data:`ARMS` and the earlier ablation's :data:`EARLIER`.

    Raises:
        ValueError: a name that is not an arm's.
    """
    if names is None:
        return ARMS
    known = {a.name: a for a in (*ARMS, *EARLIER)}
    wanted = list(dict.fromkeys(n.strip() for n in names.split(",") if n.strip()))
    unknown = [n for n in wanted if n not in known]
    if unknown or not wanted:
        raise ValueError(
            f"--arms: unknown {', '.join(unknown) or '(none)'}; arms: {', '.join(known)}"
        )
    return tuple(known[n] for n in wanted)


@dataclass(frozen=True)
class Seeds:
    """Seeds 0 .. ``rest`` - 1 for every arm, 0 .. ``top`` - 1 for the baseline and the best."""

    top: int
    rest: int


def measure(
    config: Config, plan: Plan, seeds: Seeds, test_random: Callable[[], EvalResult], png: Path,
    arms: tuple[Arm, ...] = ARMS,
) -> Ablation:  # fmt: skip
    """Every arm of ``arms`` from the first ``seeds.rest`` seeds (the baseline from all
    ``seeds.top`` at once), the random policy meanwhile; then the best arm from the further
    seeds; the curves, IQM and band per arm, in ``png``."""
    plan.root.mkdir(parents=True, exist_ok=True)
    meta = harness.run_meta()  # of the code that runs: read before it can change
    first = max(seeds.rest, 1)
    with ThreadPoolExecutor(plan.jobs) as pool:
        jobs = [pool.submit(plan.run_arm, arm, s, config) for s in range(first) for arm in arms]
        # the baseline's further seeds need no winner: queued at once, they fill idle jobs
        jobs += [pool.submit(plan.run_arm, arms[0], s, config) for s in range(first, seeds.top)]
        say("testing the uniform-random policy")
        random = test_random()
        runs = [f.result() for f in jobs]
        winner = best(runs, first)
        more = [] if winner == arms[0] else [
            pool.submit(plan.run_arm, winner, s, config) for s in range(first, seeds.top)
        ]  # fmt: skip
        runs += [f.result() for f in more]
    title = f"{config.run.name}: {plan.steps} env steps per arm, IQM over seeds, 95 % band"
    curves = {}
    for arm in dict.fromkeys(r.arm for r in runs):
        mine = of_arm(runs, arm)
        curves[f"{arm.name} ({len(mine)} seeds)"] = [r.curve for r in mine]
    plot_bands(curves, png, title, plan.steps)
    return Ablation(
        plan.steps, config.world.num_robots, random, runs, arms[0].name, winner.name, str(png),
        meta,
    )  # fmt: skip
