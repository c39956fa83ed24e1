"""``tfd slurm``: a run as one heterogeneous Slurm job (see docs/operations.md, "On a Slurm
cluster"). ``script`` prints the batch script, ``submit`` writes it into the run folder and
submits it with ``sbatch``; ``job`` and ``actor`` are what the script runs inside the job.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from common.cliargs import add_config_args, config_flags, log_to_stderr

SCRIPT_HELP = """\
Print a batch script for one heterogeneous job: component 0 (one node, --gres=gpu:1 with
--gpu) runs the router, the replay and the learner; component 1 runs --actors tasks over
--actor-nodes nodes, each a `tfd actor --id auto`, started again if it dies (--retries). The
run folder is SHARED/RUN, on a file system every node sees; its logs/ folder is made now
(Slurm opens the job's output there). The job stops cleanly --signal-margin seconds before
--time and on scancel, and resumes when requeued.
"""


def add_job_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, metavar="NAME", help="the run's name")
    p.add_argument("--actors", type=int, required=True, metavar="N", help="actor tasks")
    p.add_argument(
        "--shared", required=True, type=Path, metavar="DIR",
        help="a folder on the shared file system: the run folder is DIR/NAME (run.root_dir)",
    )  # fmt: skip
    p.add_argument("--gpu", action="store_true", help="the learner on a GPU (--gres=gpu:1)")
    p.add_argument(
        "--retries", type=int, default=5,
        help="restarts of an actor task's process per start of the job (default 5)",
    )  # fmt: skip
    p.add_argument(
        "--auth-dir", default="", metavar="DIR",
        help="credentials written by `tfd auth init` naming the head node (default: the job "
        "writes new ones into the run folder's auth/ at each start)",
    )  # fmt: skip
    p.add_argument(
        "--port", type=int, default=0,
        help="the router's port on the head (default 0: a free one, picked at each start)",
    )  # fmt: skip
    add_config_args(p)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="slurm_command", metavar="ACTION", required=True)
    for name, what in (("script", "print the batch script"), ("submit", "sbatch it")):
        p = actions.add_parser(name, help=what, description=SCRIPT_HELP)
        add_job_options(p)
        p.add_argument("--actor-nodes", type=int, default=1, metavar="M", help="actor nodes")
        p.add_argument("--time", default="24:00:00", help="time limit, [D-]HH:MM:SS")
        p.add_argument(
            "--signal-margin", type=int, default=180, metavar="S",
            help="SIGTERM this many seconds before the time limit (default 180)",
        )  # fmt: skip
        p.add_argument("--partition", default="", help="the partition of both components")
        p.add_argument("--actor-partition", default="", help="the actors' partition, if another")
        p.add_argument("--head-cpus", type=int, default=4, help="CPUs of the head (default 4)")
        p.add_argument("--actor-cpus", type=int, default=2, help="CPUs per actor (default 2)")
    job = actions.add_parser("job", help="the batch step (run by the script)")
    add_job_options(job)
    actor = actions.add_parser("actor", help="one actor task (run by the job's srun)")
    actor.add_argument("--config", required=True, type=Path, help="the run's config.toml")
    actor.add_argument("--connect", required=True, metavar="ENDPOINT", help="the router's")
    actor.add_argument("--retries", type=int, default=5, help="restarts of its process")


def run(args: argparse.Namespace) -> int:
    if args.slurm_command in ("actor", "job"):  # inside the job: log lines, stacks on SIGUSR1
        log_to_stderr()
    if args.slurm_command == "actor":
        from services.slurm import task

        return task.main(args.config, args.connect, args.retries)
    if args.slurm_command == "job":
        from services.slurm import job

        return job.main(
            args.run, args.actors, args.shared, args.auth_dir, args.port, args.retries,
            args.preset, args.config, args.overrides, args.gpu,
        )  # fmt: skip
    return script_or_submit(args)


def script_or_submit(args: argparse.Namespace) -> int:
    from services.slurm.script import JobSpec, render

    if args.config is not None:  # the job reads it on another node, from another folder
        args.config = args.config.resolve()
    spec = JobSpec(
        run=args.run, actors=args.actors, shared_dir=str(args.shared.resolve()),
        actor_nodes=args.actor_nodes, gpu=args.gpu, time=args.time,
        signal_margin_s=args.signal_margin, retries=args.retries, auth_dir=args.auth_dir,
        port=args.port, head_cpus=args.head_cpus, actor_cpus=args.actor_cpus,
        partition=args.partition, actor_partition=args.actor_partition,
        config_flags=tuple(config_flags(args)),
    )  # fmt: skip
    try:
        text = render(spec)
    except ValueError as exc:
        print(f"tfd slurm {args.slurm_command}: {exc}", file=sys.stderr)
        return 2
    spec.logs.mkdir(parents=True, exist_ok=True)
    if args.slurm_command == "script":
        print(text, end="")
        return 0
    path = spec.run_dir / "job.sbatch"
    path.write_text(text)
    done = subprocess.run(
        ["sbatch", "--parsable", str(path)], capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        print(f"tfd slurm submit: sbatch {path}: {done.stderr.strip()}", file=sys.stderr)
        return 1
    job = done.stdout.strip().split(";")[0]
    print(f"tfd slurm submit: job {job} ({path}); logs in {spec.logs}")
    return 0
