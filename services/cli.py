"""The ``tfd`` command: one entry point for every tool and service of tfdueling.

This module is the composition root: the one place that imports several services.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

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
    n = config.world.num_robots
    print(f"wrote {out} ({n} robot{'s' * (n != 1)}, scene_seed {config.world.scene_seed})")
    return 0


def _cmd_config_show(args: argparse.Namespace) -> int:
    sys.stdout.write(cfgmod.to_toml(_resolve(args), comments=not args.no_comments))
    return 0


def _cmd_config_presets(args: argparse.Namespace) -> int:
    names = cfgmod.preset_names()
    width = max(len(n) for n in names)
    for name in names:
        first = cfgmod.read_preset_text(name).splitlines()[0].lstrip("# ")
        print(f"{name:{width}}  {first}")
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


def _cmd_replay(args: argparse.Namespace) -> int:
    from services.replay import node
    from services.replay.snapshot import SnapshotError

    _log_to_stderr()
    config = _resolve(args)
    try:
        return node.main(config, start_empty=args.start_empty)
    except SnapshotError as exc:
        print(
            f"tfd replay: {exc}\n(the file is kept; pass --start-empty to start without it)",
            file=sys.stderr,
        )
        return 2


def _log_to_stderr() -> None:
    import logging

    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def _cmd_actor(args: argparse.Namespace) -> int:
    from services.actor import node

    _log_to_stderr()
    return node.main(_resolve(args), args.id, args.steps)


def _cmd_learner(args: argparse.Namespace) -> int:
    from services.learner import node

    _log_to_stderr()
    return node.main(_resolve(args), args.updates)


def _cmd_viewer(args: argparse.Namespace) -> int:
    from services.viewer import node

    _log_to_stderr()
    if args.no_serve and args.save is None:
        print(
            "tfd viewer: --no-serve needs --save FILE.rrd (else nothing is kept)", file=sys.stderr
        )
        return 2
    return node.main(_resolve(args), args.save, not args.no_serve, args.seconds)


def _cmd_router(args: argparse.Namespace) -> int:
    from services import up

    return up.router(_resolve(args).network)


def _cmd_up(args: argparse.Namespace) -> int:
    from services import up

    extra = [f"run.name={args.run}"] if args.run else []
    extra.append(f"actor.actors={args.first_actor + args.actors}")
    config = _resolve(args, *extra)
    return up.up(config, args.role, args.actors, args.first_actor, args.connect)


def _cmd_status(args: argparse.Namespace) -> int:
    from services import up

    extra = [f"run.name={args.run}"] if args.run else []
    if args.connect:
        extra.append(f"network.connect={args.connect}")
    result = up.status(_resolve(args, *extra))
    print(up.status_json(result) if args.json else up.format_status(result))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from services.local import Trainer

    if not args.local:
        print(
            "tfd train: give --local (one process); the distributed system is `tfd up`",
            file=sys.stderr,
        )
        return 2
    extra = [f"run.name={args.run}"] if args.run else []
    config = _resolve(args, *extra)
    trainer = Trainer(config, fresh=args.fresh)
    print(f"training {config.learner.variant} in {trainer.record.dir}", file=sys.stderr)
    counters = trainer.run(max_env_steps=args.steps, max_seconds=args.seconds)
    print(
        f"stopped after {counters.global_step} env steps, {trainer.learner.updates} updates, "
        f"{counters.episodes} episodes; checkpoint {trainer.record.checkpoint}"
    )
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from services.evaluate import evaluate, load_policy
    from services.learner.checkpoint import CheckpointError

    try:
        net, saved = load_policy(args.checkpoint)
    except CheckpointError as exc:
        print(f"tfd eval: {exc}", file=sys.stderr)
        return 2
    world = saved.world
    if args.preset or args.config or args.overrides:
        world = _resolve(args).world
    recorder = None
    if args.record is not None:
        from services.viewer.recorder import RunRecorder

        recorder = RunRecorder.to_file(args.record, world, f"eval-{args.checkpoint.stem}")
    try:
        result = evaluate(
            net, world, saved.reward, args.episodes, args.epsilon, args.seed, recorder=recorder
        )
    finally:
        if recorder is not None:
            recorder.close()
            print(f"tfd eval: recorded to {args.record}", file=sys.stderr)
    if args.json:
        labels = {"variant": saved.learner.variant, "robots": world.num_robots}
        print(json.dumps({**result.as_dict(), **labels, "checkpoint": str(args.checkpoint)}))
    else:
        print(
            f"{result.successes} successes out of {result.episodes} episodes "
            f"(epsilon {args.epsilon})"
        )
        print("cumulative: " + " ".join(str(n) for n in result.cumulative))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from services.report.command import report

    if not args.runs and not args.eval:
        print("tfd report: give at least one RUN_DIR or --eval FILE", file=sys.stderr)
        return 2
    return report(args.runs, args.eval, args.out, args.json, sys.stdout, sys.stderr)


def _cmd_bench_learner(args: argparse.Namespace) -> int:
    from bench import learner_bench

    config = _resolve(args)
    result = learner_bench.run(config, args.updates, args.rounds, args.fill)
    if args.json:
        out = {
            "device": config.learner.device,
            "updates_per_s": {k: round(v, 3) for k, v in result.updates_per_s.items()},
            "tfdueling_settings_per_s": {k: round(v, 3) for k, v in result.settings_per_s.items()},
            "full_step_per_s": round(result.full_step_per_s, 3),
            "bare_update_per_s": round(result.bare_update_per_s, 3),
            "ratio": round(result.ratio, 4),
        }
        print(json.dumps(out, indent=2))
    else:
        print(learner_bench.format_report(result, config.learner.device))
    return 0


def _cmd_bench_replay(args: argparse.Namespace) -> int:
    from bench import replay_bench

    result = replay_bench.run(_resolve(args), args.transitions)
    print(
        json.dumps(result.as_dict(), indent=2) if args.json else replay_bench.format_report(result)
    )
    return 0


def _cmd_bench_e2e(args: argparse.Namespace) -> int:
    from bench import e2e_bench

    config_args = (["--preset", args.preset] if args.preset else []) + (
        ["--config", str(args.config)] if args.config else []
    )
    for item in args.overrides:
        config_args += ["--set", item]
    result = e2e_bench.run(_resolve(args), config_args, args.steps, args.updates)
    print(json.dumps(result.as_dict(), indent=2) if args.json else e2e_bench.format_report(result))
    return 0


def _cmd_bench_viewer(args: argparse.Namespace) -> int:
    from bench import viewer_bench

    result = viewer_bench.run(_resolve(args), args.actors, args.rate, args.seconds)
    print(
        json.dumps(result.as_dict(), indent=2) if args.json else viewer_bench.format_report(result)
    )
    return 0


def _cmd_bench_learn(args: argparse.Namespace) -> int:
    from bench import learn_bench

    preset = args.preset or (None if args.config else "smoke")
    config = cfgmod.load(preset, args.config, ["run.name=bench-learn", *args.overrides])
    result = learn_bench.run(config, args.seconds, args.episodes, args.epsilon)
    if args.json:
        print(json.dumps(result.as_dict(), indent=2))
    else:
        print(learn_bench.format_report(result))
    return 0


if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]


def _add_preview(sub: Subparsers) -> None:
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


def _add_config(sub: Subparsers) -> None:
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


def _add_replay(sub: Subparsers) -> None:
    replay = sub.add_parser(
        "replay",
        help="the replay service: stores experience, answers sample queries over Zenoh",
        description="Serve the run's replay over Zenoh: acknowledged chunk inserts (duplicates "
        "stored once), sample queries, priority updates, stats and a status queryable, with "
        "the rate limiter of [replay]. Snapshots to runs/<run>/replay.snap every "
        "replay.snapshot_interval_s and on SIGTERM, restored at start.",
    )
    replay.add_argument(
        "--start-empty",
        action="store_true",
        help="start empty if the snapshot is corrupt or does not match (the file is kept)",
    )
    _add_config_args(replay)
    replay.set_defaults(func=_cmd_replay)


def _add_actor(sub: Subparsers) -> None:
    actor = sub.add_parser(
        "actor",
        help="an actor service: one simulator sending experience to the replay",
        description="Step one simulator with epsilon-greedy actions from a CPU copy of the "
        "network, send each robot's steps to the replay as acknowledged chunks (kept and resent "
        "until acknowledged; when the buffer is full the actor waits and says so), apply the "
        "learner's weights between steps, publish robot poses. Prints its counters as JSON "
        "at exit.",
    )
    actor.add_argument("--id", type=int, default=0, help="actor id, unique in the run (0)")
    actor.add_argument("--steps", type=int, metavar="N", help="stop after N environment steps")
    _add_config_args(actor)
    actor.set_defaults(func=_cmd_actor)


def _add_learner(sub: Subparsers) -> None:
    learner = sub.add_parser(
        "learner",
        help="the learner service: trains on batches from the replay, publishes weights",
        description="Train on mini-batches sampled from the replay (prefetched, decoded off the "
        "training thread), send priorities back when the replay is prioritised, publish weights "
        "every learner.publish_every_updates, checkpoint to runs/<run>/checkpoint.safetensors "
        "every learner.checkpoint_interval_s and on SIGTERM, resume from it at start.",
    )
    learner.add_argument("--updates", type=int, metavar="N", help="stop after N updates")
    _add_config_args(learner)
    learner.set_defaults(func=_cmd_learner)


def _add_viewer(sub: Subparsers) -> None:
    viewer = sub.add_parser(
        "viewer",
        help="the live view: the run's telemetry drawn in Rerun's web viewer",
        description="Subscribe to the run's telemetry (robot poses, moving obstacles, targets, "
        "observation images, episode results) and the services' figures, and draw them in "
        "Rerun: each actor's arena with trajectories, the images, and plots of score, "
        "successes in the last 100 episodes, length, collisions, learner loss, mean Q, "
        "updates/s, replay size and rates, actor steps/s and weights lag. Serves the web viewer "
        "on viewer.web_port (data on viewer.grpc_port) and prints the address to open. "
        "`tfd up` starts it.",
    )
    viewer.add_argument(
        "--save", type=Path, metavar="FILE.rrd", help="also record everything to this file"
    )
    viewer.add_argument(
        "--no-serve", action="store_true", help="do not serve the web viewer (needs --save)"
    )
    viewer.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    _add_config_args(viewer)
    viewer.set_defaults(func=_cmd_viewer)


def _add_system(sub: Subparsers) -> None:
    up = sub.add_parser(
        "up",
        help="start the whole system under supervisord (Ctrl-C stops it cleanly)",
        description="Write runs/<run>/supervisord.conf for the router, the replay, the learner and "
        "N actors and run supervisord in the foreground. Ctrl-C or SIGTERM stops every service "
        "with SIGTERM (replay snapshot and learner checkpoint written); a crashed service is "
        "restarted. --role actors runs only actors, e.g. on a second machine with "
        "--connect tcp/HOST:7447 (see docs/operations.md).",
    )
    up.add_argument("--actors", type=int, default=2, help="actors on this host (default 2)")
    up.add_argument("--run", metavar="NAME", help="run name (default: the config's run.name)")
    up.add_argument("--role", choices=["all", "actors"], default="all", help="what to run here")
    up.add_argument(
        "--connect", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
        help="the router's endpoint (where --role all starts it); default tcp/127.0.0.1:7447",
    )  # fmt: skip
    up.add_argument("--first-actor", type=int, default=0, help="id of this host's first actor")
    _add_config_args(up)
    up.set_defaults(func=_cmd_up)

    router = sub.add_parser(
        "router",
        help="a Zenoh router that every service connects to",
        description="Run a Zenoh session in router mode on network.listen "
        "(default tcp/127.0.0.1:7447) until SIGTERM or Ctrl-C.",
    )
    _add_config_args(router)
    router.set_defaults(func=_cmd_router)

    status = sub.add_parser(
        "status",
        help="who is alive in a run and each service's figures",
        description="List the run's live services (liveliness tokens) and ask each for its "
        "figures: replay size, inserted, sampled; learner updates and weights version; each "
        "actor's env steps, episodes, weights version and steps/s.",
    )
    status.add_argument("--run", metavar="NAME", help="run name (default: the config's run.name)")
    status.add_argument("--connect", metavar="ENDPOINT", help="router endpoint to ask through")
    status.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(status)
    status.set_defaults(func=_cmd_status)


def _add_train(sub: Subparsers) -> None:
    train = sub.add_parser(
        "train",
        help="train; --local runs all of Algorithm 1 in this one process",
        description="Train a network. With --local: the simulator, a frame-once replay and the "
        "learner in one process, writing runs/<run>/{config.toml,episodes.jsonl,learner.jsonl,"
        "checkpoint.safetensors}. A run folder with a checkpoint is resumed unless --fresh. "
        "Stops at --steps/--seconds, on Ctrl-C or SIGTERM, always leaving a checkpoint.",
    )
    train.add_argument("--local", action="store_true", help="single-process training (required)")
    train.add_argument("--run", metavar="NAME", help="run name (default: the config's run.name)")
    train.add_argument("--steps", type=int, metavar="N", help="stop after N environment steps")
    train.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    train.add_argument("--fresh", action="store_true", help="discard the run's earlier record")
    _add_config_args(train)
    train.set_defaults(func=_cmd_train)


def _add_eval(sub: Subparsers) -> None:
    ev = sub.add_parser(
        "eval",
        help="the paper's test protocol on a checkpoint",
        description="Successes out of N test episodes from random start poses (SPEC §5), and the "
        "cumulative success curve of Fig. 8. The world is the one saved in the checkpoint unless "
        "--preset/--config/--set say otherwise.",
    )
    ev.add_argument("--checkpoint", type=Path, required=True, metavar="PATH", help="a checkpoint")
    ev.add_argument("--episodes", type=int, default=100, help="test episodes (default 100)")
    ev.add_argument("--epsilon", type=float, default=0.01, help="exploration (default 0.01)")
    ev.add_argument("--seed", type=int, default=1_000_000, help="seed of the start poses")
    ev.add_argument(
        "--record", type=Path, metavar="FILE.rrd",
        help="record the test episodes for Rerun (poses each step, images, results)",
    )  # fmt: skip
    ev.add_argument(
        "--json", action="store_true",
        help="print one JSON object: successes, episodes, cumulative, variant, robots, checkpoint",
    )  # fmt: skip
    _add_config_args(ev)
    ev.set_defaults(func=_cmd_eval)


REPORT_HELP = """\
Definitions (SPEC §6). Episodes are ordered by their `episode` field; k is a 0-based position.
  number of successes at k: successful episodes among positions k-99 .. k (fewer at the start).
  Max: its largest value over the run.
  Avg, Var: mean and population variance (ddof 0) of the number of successes over the 1,000
    episodes centred on the FIRST position m of Max: positions [m-500, m+500) intersected with
    the run's range [0, n) (500 before m, m itself, 499 after).
Written to --out: table1.md (Table 1, one row per run, beside the paper's figures where the paper
has that variant and robot count), fig6-<run>.png per run (score per episode and its trailing
1,000-episode average; the number of successes with the Avg/Var window shaded), fig7.png (every
run's number of successes), fig8.png (cumulative test successes from each --eval file).
A malformed line of episodes.jsonl (also an unfinished last line of a run still being written)
is reported as FILE:LINE and skipped. A run that cannot be read (no episodes.jsonl, no episodes)
is named on stderr, the others are still reported, and the exit code is 2.
Example: tfd report runs/paper-3-* --out report/ --eval eval-tfdueling.json eval-tfddqn.json
"""


def _add_report(sub: Subparsers) -> None:
    report = sub.add_parser(
        "report",
        help="Table 1 and Fig. 6-8 of the paper from run records and tfd eval --json files",
        description="Read RUN_DIR/episodes.jsonl (and RUN_DIR/config.toml for the variant and\n"
        "the robots) of each run, print Table 1 as Markdown beside the paper's figures, and\n"
        "write it with the PNG figures to --out. Works on a run that is still going.",
        epilog=REPORT_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    report.add_argument("runs", nargs="*", metavar="RUN_DIR", help="run directories (runs/<run>)")
    report.add_argument(
        "--out", type=Path, default=Path("report"), metavar="DIR",
        help="folder for table1.md and the figures (default: report/, created)",
    )  # fmt: skip
    report.add_argument(
        "--json", action="store_true",
        help='print {RUN_DIR: {"max", "avg", "var", "episodes", ...}} instead of the table',
    )  # fmt: skip
    report.add_argument(
        "--eval", nargs="+", default=[], metavar="FILE.json",
        help="tfd eval --json outputs for Fig. 8 (give them after the run directories)",
    )  # fmt: skip
    report.set_defaults(func=_cmd_report)


def _add_bench(sub: Subparsers) -> None:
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

    learner = bench_sub.add_parser(
        "learner",
        help="updates/s per variant; full local training step vs bare update",
        description="Updates/s (batch 32) of each variant on resident tensors, and the ratio of "
        "a full local training step (sampling the frame-once store, decompression, tensor "
        "build, update) to a bare update (target >= 0.9). --set learner.device=cuda for a GPU.",
    )
    learner.add_argument("--updates", type=int, default=20, help="updates per timed block")
    learner.add_argument("--rounds", type=int, default=5, help="rounds of --updates (default 5)")
    learner.add_argument(
        "--fill", type=int, default=2000, help="real transitions in the sampled store (2000)"
    )
    learner.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(learner)
    learner.set_defaults(func=_cmd_bench_learner)

    replay = bench_sub.add_parser(
        "replay",
        help="replay memory per transition, Zenoh insert/sample rates, snapshot times",
        description="On frames rendered by the simulator: bytes held per stored transition "
        "(the store's count and RSS growth) against stacked uint8 arrays; inserted and sampled "
        "transitions/s through a real `tfd replay` on loopback (batches of 32) against "
        "in-process sampling of stacked arrays; snapshot write and restore times.",
    )
    replay.add_argument(
        "--transitions", type=int, default=400_000, help="store size for memory and snapshots"
    )
    replay.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(replay)
    replay.set_defaults(func=_cmd_bench_replay)

    e2e = bench_sub.add_parser(
        "e2e",
        help="actors, learner and weights through the real services vs their parts",
        description="Env steps/s of 1 and 2 actor processes stepping through a real replay "
        "service, each against the bare simulator loop; learner updates/s on batches "
        "prefetched from the replay vs on resident tensors; weights publish -> applied by every "
        "actor, for the full-size network.",
    )
    e2e.add_argument("--steps", type=int, default=300, help="env steps per actor (300)")
    e2e.add_argument("--updates", type=int, default=30, help="learner updates of each kind (30)")
    e2e.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(e2e)
    e2e.set_defaults(func=_cmd_bench_e2e)

    viewer = bench_sub.add_parser(
        "viewer",
        help="the live view under a flood of telemetry: actor publish cost, viewer memory",
        description="Simulated actors publish poses each step and frames once a second "
        "through a real router, first to nobody, then to a real `tfd viewer`: the publish cost "
        "with and without the viewer (ratio), what it drew and dropped, and its resident "
        "memory once a second (it must level off; --set viewer.memory_limit=64MiB shows it "
        "sooner).",
    )
    viewer.add_argument("--actors", type=int, default=8, help="simulated actors (8)")
    viewer.add_argument("--rate", type=float, default=100.0, help="steps/s of each (100)")
    viewer.add_argument("--seconds", type=float, default=60.0, help="seconds each way (60)")
    viewer.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(viewer)
    viewer.set_defaults(func=_cmd_bench_viewer)

    learn = bench_sub.add_parser(
        "learn",
        help="train the smoke preset for a time budget, then test it against random",
        description="Evidence that it learns: train (default preset smoke) for --seconds with the "
        "local trainer, then test the network (epsilon 0.01) and a uniform-random policy on the "
        "same 100 start poses. Target: greedy >= 3x random and >= 20 % success.",
    )
    learn.add_argument("--seconds", type=float, default=1500.0, help="training budget (1500)")
    learn.add_argument("--episodes", type=int, default=100, help="test episodes (default 100)")
    learn.add_argument("--epsilon", type=float, default=0.01, help="test exploration (0.01)")
    learn.add_argument("--json", action="store_true", help="print one JSON object")
    _add_config_args(learn)
    learn.set_defaults(func=_cmd_bench_learn)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tfd",
        description="tfdueling: multi-robot coordination from images with TFDueling "
        "(Wang & Deng), run as a distributed actor-learner system.",
        epilog="Run `tfd COMMAND --help` for the options of each command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_preview(sub)
    _add_config(sub)
    _add_system(sub)
    _add_replay(sub)
    _add_actor(sub)
    _add_learner(sub)
    _add_viewer(sub)
    _add_train(sub)
    _add_eval(sub)
    _add_report(sub)
    _add_bench(sub)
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
