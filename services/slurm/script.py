"""The batch script of a run on Slurm (``tfd slurm script``): pure text from a :class:`JobSpec`.

One heterogeneous job. Component 0, one node, runs the batch step, which is ``tfd slurm job``
(:mod:`services.slurm.job`): the router, the replay and the learner, with ``--gres=gpu:1``
when the learner takes a GPU. Component 1 runs the actors, ``--ntasks`` of them spread over
``--nodes``, started by that batch step with ``srun --het-group=1``. The script carries the
scheduler's side of a clean stop: ``--signal=B:TERM@margin`` warns the batch step ``margin``
seconds before the time limit, so it stops the run as ``tfd up`` would on SIGTERM, and
``--requeue`` lets a preempted or ``scontrol requeue``-d job start again and resume.

Example::

    spec = JobSpec(run="exp1", actors=8, actor_nodes=2, shared_dir="/shared/tfd", gpu=True)
    print(render(spec))
"""

from __future__ import annotations

import re
import shlex
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

TIME = re.compile(r"^(?:(\d+)-)?(\d{1,3}):(\d\d):(\d\d)$")  # [D-]HH:MM:SS
RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")  # also a file and a Zenoh key part


def time_s(limit: str) -> int:
    """Seconds in a Slurm time limit written ``[D-]HH:MM:SS``.

    Raises:
        ValueError: another form (the rule is written out, so the error says which).
    """
    m = TIME.match(limit)
    if m is None or int(m[3]) > 59 or int(m[4]) > 59:
        raise ValueError(f"--time {limit!r}: write the time limit as HH:MM:SS or D-HH:MM:SS")
    days = int(m[1] or 0)
    return ((days * 24 + int(m[2])) * 60 + int(m[3])) * 60 + int(m[4])


@dataclass(frozen=True)
class JobSpec:
    """What ``tfd slurm script`` is told; :meth:`check` holds the rules between the fields."""

    run: str
    actors: int
    shared_dir: str  # run.root_dir: the run folder is <shared_dir>/<run> on every node
    actor_nodes: int = 1
    gpu: bool = False
    time: str = "24:00:00"
    signal_margin_s: int = 180  # SIGTERM this long before the time limit: drain, checkpoint
    retries: int = 5  # restarts of one actor task inside one start of the job
    auth_dir: str = ""  # empty: the job writes the credentials into <run folder>/auth
    port: int = 0  # the router's; 0: a free one on the head node, picked at each start
    head_cpus: int = 4
    actor_cpus: int = 2
    partition: str = ""
    actor_partition: str = ""  # empty: the same as partition
    config_flags: Sequence[str] = field(default_factory=tuple)  # --preset/--config/--set ...
    python: str = sys.executable  # the same path on every node (a venv on the shared FS)

    def check(self) -> None:
        """Raises ValueError naming the option that breaks a rule."""
        if not RUN_NAME.match(self.run):
            raise ValueError(f"--run {self.run!r}: letters, digits, '-' and '_' only")
        if self.actors < 1:
            raise ValueError(f"--actors {self.actors}: at least 1")
        if not 1 <= self.actor_nodes <= self.actors:
            raise ValueError(f"--actor-nodes {self.actor_nodes}: between 1 and --actors")
        limit = time_s(self.time)
        if not 0 < self.signal_margin_s < limit:
            raise ValueError(
                f"--signal-margin {self.signal_margin_s}: above 0 and below --time ({limit} s)"
            )
        if self.retries < 0:
            raise ValueError(f"--retries {self.retries}: 0 or more")
        if not 0 <= self.port < 65536:
            raise ValueError(f"--port {self.port}: a TCP port, or 0 for a free one")
        if not Path(self.shared_dir).is_absolute():
            raise ValueError(f"--shared {self.shared_dir!r}: an absolute path (every node's)")

    @property
    def run_dir(self) -> Path:
        return Path(self.shared_dir) / self.run

    @property
    def logs(self) -> Path:
        return self.run_dir / "logs"


def job_argv(spec: JobSpec) -> list[str]:
    """The batch step's command: ``tfd slurm job`` with the run's options."""
    argv = [
        spec.python, "-m", "services.cli", "slurm", "job", "--run", spec.run,
        "--actors", str(spec.actors), "--shared", spec.shared_dir,
        "--retries", str(spec.retries), "--port", str(spec.port),
    ]  # fmt: skip
    if spec.auth_dir:
        argv += ["--auth-dir", spec.auth_dir]
    if spec.gpu:
        argv += ["--gpu"]
    return [*argv, *spec.config_flags]


def sbatch_lines(spec: JobSpec) -> list[str]:
    """The ``#SBATCH`` lines, each option with what it is for."""
    head = [(f"--nodes=1 --ntasks=1 --cpus-per-task={spec.head_cpus}", "the head node")]
    if spec.gpu:
        head.append(("--gres=gpu:1", "the learner's GPU (learner.device=cuda)"))
    if spec.partition:
        head.append((f"--partition={spec.partition}", ""))
    nodes = f"--nodes={spec.actor_nodes} --ntasks={spec.actors}"
    actors = [(f"{nodes} --cpus-per-task={spec.actor_cpus}", "the actors, spread over nodes")]
    if spec.actor_partition or spec.partition:
        actors.append((f"--partition={spec.actor_partition or spec.partition}", ""))
    options = [
        (f"--job-name=tfd-{spec.run}", ""),
        (f"--time={spec.time}", ""),
        ("--requeue", "preempted or requeued: start again and resume"),
        (f"--signal=B:TERM@{spec.signal_margin_s}", "SIGTERM before the time limit: clean stop"),
        ("--open-mode=append", "a requeued job appends to its logs"),
        (f"--output={spec.logs}/job-%j.out", "the batch step's log"),
        *head,
        ("hetjob", "component 1 follows"),
        *actors,
    ]
    width = max(len(option) for option, _ in options) + 2
    return [
        f"#SBATCH {option:{width}}# {why}" if why else f"#SBATCH {option}"
        for option, why in options
    ]


def render(spec: JobSpec) -> str:
    """The batch script; raises ValueError as :meth:`JobSpec.check`."""
    spec.check()
    lines = [
        "#!/bin/bash",
        f"# Run {spec.run!r} of tfdueling as one heterogeneous job (`tfd slurm script`).",
        *sbatch_lines(spec),
        "",
        *textwrap.wrap(
            "The batch step runs on component 0's node: it writes the credentials and the "
            f"configuration into {spec.run_dir}, starts the router, the replay and the learner, "
            "then `srun --het-group=1` with one `tfd actor --id auto` per task (each started "
            f"again up to {spec.retries} times if it dies). On SIGTERM it stops the actors first "
            "(they deliver or spool their chunks), then the learner (its checkpoint) and the "
            "replay (its snapshot).",
            width=92,
            initial_indent="# ",
            subsequent_indent="# ",
            break_on_hyphens=False,
        ),
        f"exec {shlex.join(job_argv(spec))}",
        "",
    ]
    return "\n".join(lines)
