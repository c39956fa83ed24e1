"""The command of ``tfd bench learn --ablation`` (:mod:`bench.learn_ablation` measures): its flags,
their checks, the report as text and as a Markdown table, and the files it keeps in ``--save``:
``ablation.json`` (every figure, with its provenance), ``table.md`` and ``curves.png``."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
from pathlib import Path

from bench.learn_ablation import DEFAULT_STEPS, FOLDER, Ablation, Plan, Seeds, measure, pick_arms
from bench.learn_arms import ARMS, BEFORE, EARLIER
from bench.learn_target import TestProtocol, meets, ratio
from common.config import Config
from services.evaluate import EvalResult


def _ci(pair: object, digits: int = 0) -> str:
    """``[low, high]`` of an interval; an end never reached (None) says so."""
    ends = list(pair)  # type: ignore[call-overload]
    text = [("never" if v is None else f"{v:,.{digits}f}") for v in ends]
    return f"[{text[0]}, {text[1]}]"


def _steps(x: object) -> str:
    return "never" if x is None else f"{x:,.0f}"


def table(result: Ablation) -> str:
    """The arms as a Markdown table: seeds, greedy IQM and interval, steps to 20 % and 80 %."""
    lines = [
        "| arm | what | seeds | greedy /100, IQM [95 % CI] | x random | updates per env step "
        "(per transition) | steps to 20 % IQM [CI] | steps to 80 % IQM [CI] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, a in result.summaries().items():
        lines.append(
            f"| `{name}` | {a['what']} | {a['seeds']} | {a['greedy_iqm']:.1f} "
            f"{_ci(a['greedy_ci95'], 1)} | "
            f"{ratio(float(a['greedy_iqm']), result.random.successes):.1f} | "  # type: ignore[arg-type]
            f"{a['updates_per_env_step']} ({a['updates_per_transition']}) | "
            f"{_steps(a['steps_to_20_iqm'])} {_ci(a['steps_to_20_ci95'])} | "
            f"{_steps(a['steps_to_80_iqm'])} {_ci(a['steps_to_80_ci95'])} |"
        )
    return "\n".join(lines)


def format_report(result: Ablation) -> str:
    r = result.random
    lines = [
        f"{result.steps} env steps per arm; uniform-random policy: {r.successes} successes in "
        f"{r.episodes} test episodes; commit {result.meta['commit']}",
        f"{'arm':20} {'seed':>4} {'greedy':>7} {'x random':>8} {'target':>7} {'updates':>8} "
        f"{'wall s':>7} {'updates/s':>9}",
    ]
    for run in result.runs:
        f = run.figures
        met = "met" if meets(run.successes, run.episodes, r.successes) else "missed"
        lines.append(
            f"{run.arm.name:20} {run.seed:4d} {run.successes:4d}/{run.episodes:<3d}"
            f"{ratio(run.successes, r.successes):8.2f} {met:>7} {f['updates']:8d} "
            f"{f['train_seconds']:7.0f} {f['updates_per_s']:9.2f}"
        )
    lines += ["", table(result), "", f"best arm (IQM): {result.best}"]
    for arm in dict.fromkeys(x.arm for x in result.runs):
        extra = [item for item in arm.sets if item not in BEFORE]  # what it adds
        lines.append(f"  {arm.name}: {arm.what}" + (f" ({', '.join(extra)})" if extra else ""))
    lines.append(f"training curves: {result.curves_png}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ablation's flags of ``tfd bench learn``."""
    parser.add_argument(
        "--ablation", action="store_true",
        help="train each arm of the ablation (augmentation, soft target, replay ratio, resets, "
        f"the state-based floor) for --steps (default {DEFAULT_STEPS}) env steps from the same "
        "seeds with the local trainer; IQM table, curves with bands, JSON",
    )  # fmt: skip
    parser.add_argument(
        "--seeds", type=int, default=5, metavar="S",
        help="with --ablation: seeds of the baseline and the best arm (default 5)",
    )  # fmt: skip
    parser.add_argument(
        "--seeds-rest", type=int, default=3, metavar="S",
        help="with --ablation: seeds of every other arm (default 3; at most --seeds)",
    )  # fmt: skip
    parser.add_argument(
        "--jobs", type=int, metavar="J",
        help="with --ablation: arms trained at once (default: one per two cores, at least one)",
    )  # fmt: skip
    parser.add_argument(
        "--arms", metavar="A,B",
        help="with --ablation: only these arms, the first the baseline (default: "
        f"{', '.join(a.name for a in ARMS)}; also the earlier ablation's "
        f"{', '.join(a.name for a in EARLIER)})",
    )  # fmt: skip
    parser.add_argument(
        "--reuse", action="store_true",
        help="with --ablation: take each arm and seed's figures kept by an earlier run of the "
        "same command (an interrupted ablation goes on where it stopped)",
    )  # fmt: skip
    parser.add_argument(
        "--save", type=Path, metavar="DIR",
        help="with --ablation: where ablation.json, table.md and curves.png go (default "
        f"<run.root_dir>/{FOLDER}/)",
    )  # fmt: skip


def refused(args: argparse.Namespace) -> str | None:
    """Why the flags do not go together, or None."""
    if not args.ablation and (args.arms or args.jobs or args.save or args.reuse):
        return "--arms, --jobs, --reuse and --save go with --ablation"
    if args.ablation and (args.services or args.no_random):
        return "--ablation trains with the local trainer and tests the random policy: it takes "
        "neither --services nor --no-random"
    if args.ablation and not 1 <= args.seeds_rest <= args.seeds:
        return f"--seeds-rest must be between 1 and --seeds ({args.seeds}), got {args.seeds_rest}"
    return None


def test_flags(args: argparse.Namespace) -> list[str]:
    """The test protocol's flags, for the children."""
    eps = ["--epsilon", str(args.epsilon)] if args.epsilon is not None else []
    return ["--episodes", str(args.episodes), *eps]


def kept_random(
    path: Path, flags: list[str], plan: Plan, protocol: TestProtocol, config: Config
) -> EvalResult:
    """The uniform-random policy tested, kept in ``path`` with the flags it was tested under;
    with ``plan.reuse`` a result kept under the same flags is taken instead."""
    key = [*flags, *plan.test_flags]
    old = json.loads(path.read_text()) if plan.reuse and path.exists() else {}
    if old.get("flags") == key:
        return EvalResult(**old["result"])
    result = protocol.test(None, config)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"flags": key, "result": dataclasses.asdict(result)}) + "\n")
    return result


def run(args: argparse.Namespace, config: Config, protocol: TestProtocol, flags: list[str]) -> int:
    """``tfd bench learn --ablation``: measure, print the report (or the JSON), keep the JSON,
    the table and the curves in ``--save``."""
    root = Path(config.run.root_dir) / FOLDER
    jobs = args.jobs or max(1, (os.cpu_count() or 1) // 2)
    plan = Plan(
        flags, args.steps or DEFAULT_STEPS, args.seconds, test_flags(args), root, jobs, args.reuse
    )
    try:
        arms = pick_arms(args.arms)
    except ValueError as exc:
        print(f"tfd bench learn: {exc}", file=sys.stderr)
        return 2
    save = args.save or root
    random = functools.partial(kept_random, root / "random.json", flags, plan, protocol, config)
    seeds = Seeds(args.seeds, args.seeds_rest)
    result = measure(config, plan, seeds, random, save / "curves.png", arms)
    data = result.as_dict()
    (save / "ablation.json").write_text(json.dumps(data, indent=1) + "\n")
    (save / "table.md").write_text(table(result) + "\n")
    print(json.dumps(data, indent=2) if args.json else format_report(result))
    return 0
