"""When a task's process is started again inside the job: pure rules, no process or clock.

Slurm never restarts a task of a step: a task whose process dies stays dead until the job
ends. So each actor task runs its ``tfd actor`` under a keeper (:mod:`services.slurm.task`),
which asks :class:`RestartPolicy` after every exit:

- the keeper was told to stop (SIGTERM: ``scancel``, the time limit's warning, a requeue):
  never again; the task ends with 0 when the process stopped cleanly (status 0, or by the
  SIGTERM itself), else with the process's status;
- the process ended with status 0 on its own (it had done what it was told, ``--steps``): the
  task ends with 0;
- any other end (a status other than 0, a signal: SIGKILL, the kernel's out-of-memory killer):
  started again after ``backoff_s``, at most ``retries`` times per start of the job, since a
  process that fails at every start (a broken installation, a missing file) would otherwise
  spin until the time limit; then the task ends with status 1 and the log says why.

Example::

    policy = RestartPolicy(retries=2)
    policy.on_exit(-9, stopping=False)   # Verdict(restart=True, ...'killed by SIGKILL'...)
    policy.on_exit(1, stopping=False)    # restart 2 of 2
    policy.on_exit(1, stopping=False)    # Verdict(restart=False, exit_code=1, ...gave up...)
"""

from __future__ import annotations

import signal
from dataclasses import dataclass


def describe(returncode: int) -> str:
    """How a process ended, from its ``Popen.returncode`` (negative: killed by that signal)."""
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"was killed by {name}"
    return f"exited with status {returncode}"


@dataclass(frozen=True)
class Verdict:
    restart: bool
    exit_code: int  # the task's, when it does not restart
    reason: str  # one line for the task's log
    delay_s: float = 0.0


class RestartPolicy:
    """At most ``retries`` restarts; see the module docstring for the rules."""

    def __init__(self, retries: int, backoff_s: float = 1.0) -> None:
        if retries < 0:
            raise ValueError(f"retries {retries}: 0 or more")
        self.retries = retries
        self.backoff_s = backoff_s
        self.restarts = 0

    def on_exit(self, returncode: int, stopping: bool) -> Verdict:
        """What to do now that the process ended with ``returncode``."""
        how = describe(returncode)
        if stopping:
            clean = returncode in (0, -signal.SIGTERM, 128 + signal.SIGTERM)
            return Verdict(False, 0 if clean else returncode, f"stopped: the process {how}")
        if returncode == 0:
            return Verdict(False, 0, "the process ended by itself with status 0: done")
        if self.restarts >= self.retries:
            return Verdict(
                False, 1, f"the process {how}; gave up after {self.restarts} restarts (--retries)"
            )
        self.restarts += 1
        return Verdict(
            True, 0,
            f"the process {how}; starting it again (restart {self.restarts} of {self.retries})",
            self.backoff_s,
        )  # fmt: skip
