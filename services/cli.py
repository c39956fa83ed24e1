"""The ``tfd`` command: one entry point for every tool and service of tfdueling.

This module is the composition root: the one place that imports several services.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from common import config as cfgmod
from common.config import Config, ConfigError

CONFIG_HELP = (
    "Configuration precedence: defaults < --preset NAME or --config FILE "
    "< --set section.key=value. `tfd config show` prints every key with its meaning."
)


def _add_config_args(parser: argparse.ArgumentParser) -> None:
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


def _resolve(args: argparse.Namespace, *extra: str) -> Config:
    return cfgmod.load(args.preset, args.config, [*args.overrides, *extra])


def _cmd_preview(args: argparse.Namespace) -> int:
    from services.actor.preview import write_preview

    extra = []
    if args.robots is not None:
        extra.append(f"world.num_robots={args.robots}")
    if args.seed is not None:
        extra += [f"world.scene_seed={args.seed}", f"world.seed={args.seed}"]
    config = _resolve(args, *extra)
    out = write_preview(config.world, args.out)
    print(f"wrote {out} ({config.world.num_robots} robots, scene_seed {config.world.scene_seed})")
    return 0


def _cmd_config_show(args: argparse.Namespace) -> int:
    sys.stdout.write(cfgmod.to_toml(_resolve(args), comments=not args.no_comments))
    return 0


def _cmd_config_presets(args: argparse.Namespace) -> int:
    for name in cfgmod.preset_names():
        first = cfgmod.read_preset_text(name).splitlines()[0].lstrip("# ")
        print(f"{name:10} {first}")
    return 0


def _cmd_bench_env(args: argparse.Namespace) -> int:
    from bench import env_bench

    config = _resolve(args)
    robots = tuple(args.robots) if args.robots else env_bench.DEFAULT_ROBOTS
    for n in robots:
        if not 1 <= n <= cfgmod.MAX_ROBOTS:
            raise ConfigError(f"--robots {n}: must be between 1 and {cfgmod.MAX_ROBOTS}")
    results = env_bench.run(config.world, config.reward, robots, args.steps, args.rounds)
    if args.json:
        out = {
            "robots": {str(r.robots): r.as_dict() for r in results},
            "settings": {"steps": args.steps, "rounds": args.rounds},
        }
        print(json.dumps(out, indent=2))
    else:
        print(env_bench.format_table(results))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tfd",
        description="tfdueling: multi-robot coordination from images with TFDueling "
        "(Wang & Deng), run as a distributed actor-learner system.",
        epilog="Run `tfd COMMAND --help` for the options of each command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    preview = sub.add_parser(
        "preview",
        help="render one PNG sheet of the world and of each robot's network inputs",
        description="Reset a world and write one PNG: the rendered top view (robots numbered), "
        "and for each robot its top crop s_T and first-person frame s_F as the network sees them.",
    )
    preview.add_argument("--out", type=Path, required=True, metavar="FILE.png", help="PNG to write")
    preview.add_argument("--robots", type=int, metavar="N", help="robots (and targets), 1-8")
    preview.add_argument(
        "--seed", type=int, metavar="S", help="seed of the scene layout and of the start poses"
    )
    _add_config_args(preview)
    preview.set_defaults(func=_cmd_preview)

    config = sub.add_parser(
        "config",
        help="show the resolved configuration or the presets",
        description="Inspect configuration. `tfd config show` prints what --preset/--config/--set "
        "resolve to, every key commented; `tfd config presets` lists the shipped presets.",
    )
    config_sub = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = config_sub.add_parser(
        "show",
        help="print the resolved configuration as TOML, each key with its meaning",
        description="Print the configuration that --preset/--config/--set resolve to, as a TOML "
        "file you can edit and pass back with --config.",
    )
    show.add_argument("--no-comments", action="store_true", help="leave out the help comments")
    _add_config_args(show)
    show.set_defaults(func=_cmd_config_show)
    presets = config_sub.add_parser("presets", help="list the shipped presets")
    presets.set_defaults(func=_cmd_config_presets)

    bench = sub.add_parser(
        "bench",
        help="benchmarks that report a ratio against a baseline",
        description="Benchmarks. Each measures the system and, in the same run, a baseline on the "
        "same machine, and reports the ratio: shared machines are noisy, ratios much less so.",
    )
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    env = bench_sub.add_parser(
        "env",
        help="environment steps/s vs the bare PyBullet render+step loop",
        description="Environment steps/s for 2, 3 and 4 robots and, in the same run, the same "
        "number of bare PyBullet calls (one top render, N first-person renders, one physics "
        "step) as the floor; prints both and their ratio (target >= 0.85).",
    )
    env.add_argument(
        "--robots", type=int, nargs="+", metavar="N", help="robot counts to measure (default 2 3 4)"
    )
    env.add_argument("--steps", type=int, default=200, help="steps per timed block (default 200)")
    env.add_argument(
        "--rounds", type=int, default=5, help="alternating blocks per loop (default 5)"
    )
    env.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(env)
    env.set_defaults(func=_cmd_bench_env)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"tfd: config error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
