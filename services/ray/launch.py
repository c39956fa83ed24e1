"""``python -m services.ray.launch PARENT -- ARGV...``: run ``ARGV`` so that it dies with its
Ray worker.

The kernel sends the process SIGKILL when the thread that started it ends
(``PR_SET_PDEATHSIG``), and it refuses to start when ``PARENT`` is already gone. Ray ends a
worker's children when the worker exits, but not when it is killed (``ray stop --force``, a
lost node, the memory monitor): without this a service would outlive its Ray actor, and a
restarted one would run beside it.

The service starts with no signal blocked: a process inherits the blocked signals of the thread
that forked it, and a Ray worker's main thread blocks SIGINT, which a service would otherwise
keep blocked for its whole life (``kill -INT`` or a terminal's Ctrl-C would not reach it).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def main(argv: list[str]) -> int:
    if len(argv) < 3 or argv[1] != "--" or not argv[0].isdigit():
        print("usage: python -m services.ray.launch PARENT_PID -- ARGV...", file=sys.stderr)
        return 2
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        print(f"prctl(PR_SET_PDEATHSIG): {os.strerror(ctypes.get_errno())}", file=sys.stderr)
        return 1
    if os.getppid() != int(argv[0]):  # the worker died before the signal was armed
        return 1
    signal.pthread_sigmask(signal.SIG_SETMASK, [])  # exec keeps the mask, and tfd up's is empty
    os.execv(argv[2], argv[2:])
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
