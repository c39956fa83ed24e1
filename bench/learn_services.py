"""The services side of ``tfd bench learn --services``: the local trainer's experiment through
the real system.

``tfd up --actors 1 --set viewer.enabled=false`` (router, replay, learner, one actor under
supervisord) runs in a run folder of its own, emptied first so nothing resumes, with its router on
a free loopback port. The actor's status is polled until it reports the env-step budget (or the
time cap is spent); then SIGTERM stops every service and the learner writes its checkpoint, which
the bench tests. The services' last status figures are kept: the learner's policy lag, the
actor's resends, duplicates and drops, the replay's duplicates.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from bench import harness
from common.run_record import RunPaths
from common.wire import ActorStatus, Keys, LearnerStatus, ReplayStatus
from services.learner.checkpoint import read_info

RUN = "bench-learn-services"
STARTUP_S = 180.0  # router, replay, learner and actor importing torch on a busy machine
POLL_S = 0.25  # the actor runs on for at most this long past the budget, and its stop
PROGRESS_S = 30.0
UP_LOG = "up.log"  # what `tfd up` and supervisord say, beside the run's logs/
STOP_S = 150.0  # supervisord gives each service up to 60 s (services/up.py STOP_WAIT_S)


@dataclass(frozen=True)
class ServicesRun:
    """What the services did: the budget spent and each service's last status."""

    paths: RunPaths
    train_seconds: float
    env_steps: int  # the actor's, at its stop
    updates: int  # the learner's, in its checkpoint
    learner: LearnerStatus | None
    actor: ActorStatus | None
    replay: ReplayStatus | None

    def figures(self) -> dict[str, Any]:
        """The delivery and lag figures the bench reports (NaN: not measured; -1: no status)."""
        nan = float("nan")
        lg, ac, rp = self.learner, self.actor, self.replay
        return {
            "lag_versions_mean": lg.lag_versions_mean if lg else nan,
            "lag_versions_p95": lg.lag_versions_p95 if lg else nan,
            "lag_s_mean": lg.lag_s_mean if lg else nan,
            "lag_s_p95": lg.lag_s_p95 if lg else nan,
            "actor_resends": ac.resends if ac else -1,
            "actor_duplicates": ac.duplicates if ac else -1,
            "actor_dropped": ac.dropped if ac else -1,
            "replay_duplicates": rp.duplicates if rp else -1,
        }


def say(msg: str) -> None:
    print(f"bench learn: services: {msg}", file=sys.stderr, flush=True)


def up_argv(config_flags: list[str], root: Path, endpoint: str) -> list[str]:
    """``tfd up`` for the bench: one actor, no viewer, the bench's run folder and router port."""
    return harness.tfd_argv(
        "up", *config_flags, "--actors", "1", "--run", RUN, "--connect", endpoint,
        "--set", "viewer.enabled=false", "--set", f"run.root_dir={root}",
    )  # fmt: skip


def train(
    config_flags: list[str], root: Path, steps: int | None, seconds: float | None
) -> ServicesRun:
    """Run the services until the actor has made ``steps`` env steps or ``seconds`` have passed,
    then stop them; ``RuntimeError`` (with the log's tail) when they fail to start or to stop."""
    paths = RunPaths(root / RUN)
    shutil.rmtree(paths.dir, ignore_errors=True)  # a fresh run: no checkpoint or snapshot
    paths.dir.mkdir(parents=True)
    log = paths.dir / UP_LOG
    port = harness.free_port()
    keys = Keys(RUN)
    start = time.monotonic()
    with open(log, "wb") as out:
        argv = up_argv(config_flags, root, harness.loopback(port))
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)
    say(f"tfd up in {paths.dir}; waiting for the actor")
    try:
        with harness.open_session(port) as s:
            harness.wait_alive(s, keys.alive("actor", 0), timeout_s=STARTUP_S)
            actor = _follow(s, keys, proc, steps, seconds, start)
            learner = harness.query_status(s, keys.status("learner"), LearnerStatus)
            replay = harness.query_status(s, keys.status("replay"), ReplayStatus)
        elapsed = time.monotonic() - start
    except BaseException as exc:  # Ctrl-C too: never leave the services running
        _stop_up(proc)
        if isinstance(exc, TimeoutError | RuntimeError):
            raise RuntimeError(f"{exc}\n{_tail(paths)}") from exc
        raise
    say(f"{actor.env_steps} env steps in {elapsed:.0f} s; stopping (the learner checkpoints)")
    if _stop_up(proc) != 0 or not paths.checkpoint.exists():
        raise RuntimeError(f"tfd up did not stop cleanly with a checkpoint\n{_tail(paths)}")
    steps_done = final_env_steps(paths) or actor.env_steps
    updates = int(read_info(paths.checkpoint).counters.get("updates", 0))
    return ServicesRun(paths, elapsed, steps_done, updates, learner, actor, replay)


def final_env_steps(paths: RunPaths) -> int | None:
    """The actor's env steps at its stop (a few more than its last status said): from the JSON
    line of counters it prints as it exits, the last line of its log that is one."""
    lines = [
        line for log in paths.logs.glob("actor-*.log")
        for line in log.read_text(errors="replace").splitlines()
    ]  # fmt: skip
    for line in reversed(lines):
        try:
            return int(json.loads(line)["env_steps"])
        except (ValueError, KeyError, TypeError):
            continue
    return None


def _follow(
    s: zenoh.Session,
    keys: Keys,
    proc: subprocess.Popen[bytes],
    steps: int | None,
    seconds: float | None,
    start: float,
) -> ActorStatus:
    """The actor's status once it reports ``steps`` env steps, or when ``seconds`` are up."""
    last: ActorStatus | None = None
    shown = time.monotonic()
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"tfd up exited with {proc.returncode} while training")
        status = harness.query_status(s, keys.status("actor", 0), ActorStatus)
        last = status or last
        now = time.monotonic()
        done_steps = last is not None and steps is not None and last.env_steps >= steps
        if last is not None and (done_steps or (seconds is not None and now - start >= seconds)):
            return last
        if last is not None and now - shown >= PROGRESS_S:
            say(f"{last.env_steps} env steps ({last.steps_per_s:.1f}/s)")
            shown = now
        time.sleep(POLL_S)


def _stop_up(proc: subprocess.Popen[bytes]) -> int:
    """SIGTERM to ``tfd up`` (it stops supervisord, and each service gets its clean stop); its
    exit code. If it outlives ``STOP_S``, it, supervisord and the services are killed and -9 is
    returned."""
    children = _children(proc.pid)  # each service is its own process group: ask now
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=STOP_S)
    except subprocess.TimeoutExpired:
        for pid in {*_children(proc.pid), *children}:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.kill()
        proc.wait()
        return -9


def _children(pid: int) -> list[int]:
    """Every process below ``pid``: ``tfd up``'s supervisord and its services (Linux
    ``/proc``; none elsewhere)."""
    try:
        direct = [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return []
    return [p for child in direct for p in (child, *_children(child))]


def _tail(paths: RunPaths, lines: int = 20) -> str:
    """The last lines of ``tfd up``'s output and of each service's log."""
    out = []
    for path in [paths.dir / UP_LOG, *sorted(paths.logs.glob("*.log"))]:
        said = path.read_text(errors="replace").splitlines() if path.exists() else []
        out += [f"--- {path}", *said[-lines:]]
    return "\n".join(out)
