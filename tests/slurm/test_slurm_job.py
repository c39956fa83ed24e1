"""One run as a heterogeneous Slurm job on a real cluster (:mod:`tests.slurm.cluster`): the
head (router, replay, learner) on n1, two actor tasks on n2 and n3.

The tests share one run and go on where the one before left it (a smoke-preset run and few
steps, to keep the time down):

1. the script `tfd slurm script` prints, submitted with ``sbatch``, trains: the replay fills,
   the learner updates, both actors deliver from their own nodes on learned weights, and
   ``tfd status`` answers from the login node and from an actor's node;
2. one actor's process SIGKILLed is started again inside the job, its task's log says why;
3. ``scontrol requeue``: the job stops (checkpoint, snapshot, spools) and starts again, and the
   learner's update count and weights version go on above what they were;
4. the job's time limit, brought near with ``scontrol update``: the batch step's warning
   (``--signal=B:TERM@N``) stops the run cleanly, checkpoint first, before the limit;
5. the same job submitted again (``tfd slurm submit``) resumes the run; ``scancel`` stops it
   with the checkpoint written and nothing left running on any node; then every chunk an
   actor was acknowledged for is in the replay, each stored once, or still in its spool.
"""

from __future__ import annotations

import math
import os
import re
import signal
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bench.harness import tfd_argv
from common import config as cfgmod
from common.config import ConfigError
from services.actor.spool import recover
from services.learner import checkpoint
from services.up import status
from tests.multihost.cluster import ActorProcess, actor_processes, read_snapshot, wait_for
from tests.slurm.cluster import SlurmCluster

pytestmark = pytest.mark.timeout(300)

RUN = "slurm-smoke"
ACTORS = 2
MARGIN_S = 120  # --signal-margin: see test 4 for why this much
SETTINGS = (
    "replay.min_size_transitions=200", "learner.publish_every_updates=5",
    "learner.batch_size=8", "learner.batches_per_request=2", "actor.chunk_steps=16",
    "learner.checkpoint_interval_s=5", "learner.precision=fp32",
    # as in tests/multihost: a learner this slow would hold the actors back at the default ratio
    "replay.samples_per_insert=0.25",
)  # fmt: skip
STARTED = re.compile(r"actor task (\d+) on (n\d): the process was killed by SIGKILL; starting it")
TERM = "SIGTERM: stopping the actors, then the learner and the replay"
STOPPED = re.compile(r"stopped at update (\d+); checkpoint written")


@dataclass
class Run:
    slurm: SlurmCluster
    shared: Path
    script: Path
    job: str = ""
    killed: ActorProcess | None = None
    acked_seen: int = 0  # the killed actor's chunks acknowledged, by its last status
    before: dict[str, int] = field(default_factory=dict)

    @property
    def dir(self) -> Path:
        return self.shared / RUN

    def status(self) -> dict[str, Any]:
        """``tfd status`` from the login node, with the credentials the job wrote."""
        try:  # no credentials or no router yet while the job starts
            observer = cfgmod.load(
                "smoke", None, [f"run.name={RUN}", f"network.auth_dir={self.dir / 'auth'}"]
            )
            return status(observer, timeout_s=2.0)
        except (ConfigError, zenoh.ZError) as exc:
            return {"alive": [], "actors": [], "error": str(exc)}

    def log(self, name: str) -> str:
        path = self.dir / "logs" / name
        return path.read_text(errors="replace") if path.exists() else ""

    def actors(self) -> list[ActorProcess]:
        """Every actor process of every task and every start, from the tasks' logs."""
        return [
            p for k in range(ACTORS)
            for p in actor_processes(f"task-{k}", self.log(f"actor-task-{k}.log"))
        ]  # fmt: skip

    def report(self) -> str:
        logs = sorted((self.dir / "logs").glob("*")) if (self.dir / "logs").is_dir() else []
        tails = [f"--- {p.name}\n{p.read_text(errors='replace')[-2500:]}" for p in logs]
        return "\n".join([*tails, self.slurm.logs()])

    def submit(self) -> str:
        """The script as ``tfd slurm script`` printed it, given to ``sbatch``."""
        done = self.slurm.run("sbatch", "--parsable", str(self.script))
        assert done.returncode == 0, done.stderr
        self.job = done.stdout.strip().split(";")[0]
        return self.job

    def tfd_submit(self) -> str:
        """``tfd slurm submit`` with the same options: it writes the script into the run
        folder and gives it to ``sbatch`` itself."""
        done = self.slurm.run(
            *tfd_argv("slurm", "submit", *job_options(self.shared)), timeout_s=120
        )
        assert done.returncode == 0, done.stderr
        found = re.search(r"tfd slurm submit: job (\d+) ", done.stdout)
        assert found, done.stdout
        assert (self.dir / "job.sbatch").read_text() == self.script.read_text()
        self.job = found[1]
        return self.job


def job_options(shared: Path) -> list[str]:
    """The options of this run's job (small: one CPU per task, few retries, a 2-minute margin)."""
    return [
        "--run", RUN, "--actors", str(ACTORS), "--actor-nodes", "2", "--shared", str(shared),
        "--time", "00:10:00", "--signal-margin", str(MARGIN_S), "--head-cpus", "1",
        "--actor-cpus", "1", "--retries", "3", "--preset", "smoke",
        *[arg for item in SETTINGS for arg in ("--set", item)],
    ]  # fmt: skip


@pytest.fixture(scope="module")
def run(slurm: SlurmCluster) -> Iterator[Run]:
    shared = slurm.tmp / "shared"  # every node sees this machine's file system
    shared.mkdir()
    script = shared / "job.sbatch"
    made = slurm.run(*tfd_argv("slurm", "script", *job_options(shared)), timeout_s=120)
    assert made.returncode == 0, made.stderr
    script.write_text(made.stdout)
    state = Run(slurm, shared, script)
    yield state
    if state.job:
        slurm.run("scancel", state.job)


def trained(s: dict[str, Any]) -> bool:
    found = s.get("actors", [])
    return bool(
        s.get("learner", {}).get("updates", 0) > 0 and s.get("replay", {}).get("size", 0) > 0
        and len(found) == ACTORS
        and all(a["chunks_sent"] > 0 and a["weights_version"] >= 1 for a in found)
    )  # fmt: skip


def wait_running(run: Run, restarts: int, timeout_s: float = 120) -> None:
    """Until the job runs again after ``restarts`` requeues (nudging the idle scheduler)."""

    def read() -> dict[str, str]:
        run.slurm.nudge(run.job)
        return run.slurm.job(run.job)

    wait_for(
        read, lambda j: j.get("JobState") == "RUNNING" and int(j.get("Restarts", 0)) == restarts,
        timeout_s, f"job {run.job} running after {restarts} requeues", every_s=2.0,
    )  # fmt: skip


def wait_gone(run: Run, timeout_s: float = 120) -> dict[str, str]:
    """Until the job has ended (no longer running or completing); its last record."""
    return wait_for(
        lambda: run.slurm.job(run.job),
        lambda j: j.get("JobState") not in ("RUNNING", "COMPLETING", "CONFIGURING"), timeout_s,
        f"job {run.job} ended",
    )  # fmt: skip


def stops(run: Run) -> list[int]:
    """The update count of each learner stop the learner's log records."""
    return [int(n) for n in STOPPED.findall(run.log("learner.log"))]


def test_the_script_trains_with_actors_on_two_nodes(run: Run) -> None:
    try:
        run.submit()
        s = wait_for(run.status, trained, 240, "the job trained with both actors delivering")
        hosts = {a["host"] for a in s["actors"]}
        assert hosts == {"host-n2", "host-n3"}, s["actors"]
        assert (run.dir / "auth").stat().st_mode & 0o777 == 0o700
        listening = re.findall(r"tfd router: listening on (.+)", run.log("router.log"))
        assert listening and all(e.startswith("tls/") for e in listening[-1].split(", "))
        # tfd status from an actor's node, with the same folder
        shown = run.slurm.hosts["n3"].run(
            tfd_argv("status", "--run", RUN, "--set", f"network.auth_dir={run.dir / 'auth'}",
                     "--json"), timeout_s=120,
        )  # fmt: skip
        assert shown.returncode == 0, shown.stderr
        assert '"actors"' in shown.stdout and "host-n2" in shown.stdout, shown.stdout
    except BaseException:
        print(run.report())
        raise


def test_an_actor_killed_by_sigkill_is_started_again_inside_the_job(run: Run) -> None:
    try:
        host = run.slurm.hosts["n2"]
        pids = [
            pid for pid in host.pids()
            if b"services.cli actor --id auto" in Path(f"/proc/{pid}/cmdline").read_bytes()
            .replace(b"\0", b" ")
        ]  # fmt: skip
        assert len(pids) == 1, run.slurm.node_processes()
        before = {p.incarnation for p in run.actors()}
        victim_id = next(a["id"] for a in run.status()["actors"] if a["host"] == "host-n2")
        run.acked_seen = next(
            a["chunks_sent"] for a in run.status()["actors"] if a["id"] == victim_id
        )
        os.kill(pids[0], signal.SIGKILL)
        fresh = wait_for(
            run.actors, lambda ps: any(p.incarnation not in before for p in ps), 120,
            "a new actor process stepping after the SIGKILL",
        )  # fmt: skip
        run.killed = next(p for p in fresh if p.actor == victim_id and p.incarnation in before)
        logs = "".join(run.log(f"actor-task-{k}.log") for k in range(ACTORS))
        assert STARTED.search(logs), logs[-3000:]
        wait_for(
            run.status, lambda s: any(
                a["id"] == victim_id and a["chunks_sent"] > 0 for a in s.get("actors", [])
            ), 120, "the restarted actor delivering",
        )  # fmt: skip
    except BaseException:
        print(run.report())
        raise


def test_scontrol_requeue_resumes_the_run(run: Run) -> None:
    try:
        s = run.status()
        updates, version = s["learner"]["updates"], s["learner"]["weights_version"]
        done = run.slurm.run("scontrol", "requeue", run.job)
        assert done.returncode == 0, done.stderr
        wait_running(run, restarts=1)
        resumed = wait_for(
            run.status, lambda s: trained(s) and s["learner"]["updates"] > max(stops(run)),
            240, "the requeued job training on",
        )  # fmt: skip
        assert stops(run) and stops(run)[-1] >= updates
        assert resumed["learner"]["weights_version"] > version
        assert re.search(rf"resumed .*: update {stops(run)[-1]},", run.log("learner.log"))
        run.before = {"updates": resumed["learner"]["updates"]}
    except BaseException:
        print(run.report())
        raise


def test_a_job_reaching_its_time_limit_checkpoints_first(run: Run) -> None:
    """Slurm's time limits are whole minutes and it checks them every 30 s or so: a limit at
    the first whole minute at least 70 s from now (so 70-129 s from now) has its warning (120 s
    before it) due within 10 s, and leaves a minute for the check and the stop."""
    try:
        elapsed = int(run.slurm.job(run.job)["RunTime"].split(":")[-2]) * 60 + int(
            run.slurm.job(run.job)["RunTime"].split(":")[-1]
        )
        minutes = math.ceil((elapsed + 70) / 60)
        done = run.slurm.run("scontrol", "update", f"JobId={run.job}", f"TimeLimit={minutes}")
        assert done.returncode == 0, done.stderr
        stopped_before = len(stops(run))
        warned = run.log(f"job-{run.job}.out").count(TERM)  # the requeue's stop said it too
        ended = wait_gone(run, 240)
        assert ended.get("JobState") == "COMPLETED", ended  # it ended itself, before the limit
        assert run.log(f"job-{run.job}.out").count(TERM) == warned + 1
        assert len(stops(run)) == stopped_before + 1
        saved = checkpoint.read_info(run.dir / "checkpoint.safetensors").counters
        assert saved["updates"] == stops(run)[-1] >= run.before["updates"]
    except BaseException:
        print(run.report())
        raise


def test_scancel_stops_it_cleanly_and_nothing_acknowledged_is_lost(run: Run) -> None:
    try:
        last = stops(run)[-1]
        run.tfd_submit()
        s = wait_for(
            run.status, lambda s: trained(s) and s["learner"]["updates"] > last, 240,
            "the job submitted again training on from the checkpoint",
        )  # fmt: skip
        sent = {a["id"]: a["chunks_sent"] for a in s["actors"]}
        wait_for(
            run.status, lambda s: len(s.get("actors", [])) == ACTORS and all(
                a["chunks_sent"] > sent.get(a["id"], 0) for a in s["actors"]
            ), 120, "every actor delivering more",
        )  # fmt: skip
        assert run.slurm.run("scancel", run.job).returncode == 0
        assert wait_gone(run).get("JobState") == "CANCELLED"
        wait_for(run.slurm.node_processes, lambda p: not p, 60, "no process left on any node")
        saved = checkpoint.read_info(run.dir / "checkpoint.safetensors").counters
        assert saved["updates"] == stops(run)[-1] > last
        account(run)
    except BaseException:
        print(run.report())
        raise


def account(run: Run) -> None:
    """The replay's snapshot against what the actors said, as tests/multihost count it:
    every incarnation's stored seqs are 0..k, each once; the chunks stored are those the actor
    processes were acknowledged for (each counts a chunk once, at its first ack: a resend of a
    spooled chunk already stored is answered "duplicate" and counted by the process that sent
    it again), plus those stored whose ack never came, still in a spool; the SIGKILLed process
    printed no counters: what it was acknowledged for lies between its last status and what
    its incarnation stored."""
    snap = read_snapshot(run.dir)
    procs = run.actors()
    assert set(snap.stored) <= {(p.actor, p.incarnation) for p in procs}, snap.stored
    for key, stored in snap.stored.items():
        assert stored.contiguous, (key, stored)
    assert run.killed is not None
    unacked = 0
    for ident in {p.actor for p in procs}:
        for chunk in recover(run.dir / f"actor-{ident}.spool"):
            row = snap.stored.get((chunk.actor, chunk.incarnation))
            unacked += row is not None and chunk.seq < row.high
    acked = 0
    for p in procs:
        if p.counters is None:
            assert p.incarnation == run.killed.incarnation, p
            continue
        assert p.counters["dropped"] == 0, p
        acked += p.counters["chunks_sent"]
    total = sum(stored.count for stored in snap.stored.values())
    victim = snap.stored.get((run.killed.actor, run.killed.incarnation))
    killed_acked = total - acked - unacked
    assert run.acked_seen <= killed_acked <= (victim.count if victim else 0), (
        total, acked, unacked, run.acked_seen, victim,
    )  # fmt: skip
    print(f"slurm figures: stored {total} chunks ({snap.inserted} transitions), acked {acked} "
          f"+ killed {killed_acked} + stored but spooled {unacked}")  # fmt: skip
