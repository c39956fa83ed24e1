"""``tfd slurm actor``: one actor task of the job, its ``tfd actor`` kept running.

Each task of ``srun --het-group=1`` runs this keeper; it runs ``tfd actor --id auto --slot K``
as its child, K being the task's rank (``SLURM_PROCID``), so a restarted actor, or the same
task after a requeue, takes its old id back and resends its spool. When the child dies the
keeper asks :class:`~services.slurm.restart.RestartPolicy` and logs the verdict with the
task, the node and how the process ended, e.g. ``actor task 1 on n3: the process was killed
by SIGKILL; starting it again (restart 1 of 5)``. SIGTERM and SIGINT go on to the child (under
``scancel`` Slurm signals every process of the step, so the child may get it twice: a
service's stop is idempotent) and the keeper waits for it to finish its clean stop.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from types import FrameType

from services.slurm.restart import RestartPolicy

log = logging.getLogger("tfd.slurm")


def actor_argv(config: Path, connect: str, slot: int) -> list[str]:
    """The child's command: an actor claiming a free id, the slot's old one when free. The
    router's endpoint is given, not read from ``config.toml``: the services on the head write
    that file with their own (loopback) endpoint."""
    return [
        sys.executable, "-m", "services.cli", "actor", "--id", "auto", "--slot", str(slot),
        "--config", str(config), "--set", f"network.connect={connect}",
    ]  # fmt: skip


def keep(argv: list[str], policy: RestartPolicy, name: str) -> int:
    """Run ``argv`` until it ends for good (see the policy); the task's exit status."""
    stop = threading.Event()
    child: subprocess.Popen[bytes] | None = None

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()
        if child is not None and child.poll() is None:
            child.send_signal(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while True:
        child = subprocess.Popen(argv)
        log.info("%s: started pid %d: %s", name, child.pid, " ".join(argv))
        returncode = child.wait()
        verdict = policy.on_exit(returncode, stop.is_set())
        log.log(
            logging.WARNING if verdict.restart else logging.INFO, "%s: %s", name, verdict.reason
        )
        if not verdict.restart:
            return verdict.exit_code
        if stop.wait(verdict.delay_s):
            return 0


def main(config: Path, connect: str, retries: int) -> int:
    """``tfd slurm actor``: the task's rank and node from Slurm's environment."""
    slot = int(os.environ.get("SLURM_PROCID", "0"))
    node = os.environ.get("SLURMD_NODENAME", "?")
    argv = actor_argv(config, connect, slot)
    return keep(argv, RestartPolicy(retries), f"actor task {slot} on {node}")
