"""The crash-loop watcher: a supervisord event listener that ``tfd up`` starts beside the
services (``python -m services.crashwatch RUN_DIR``).

It reads supervisord's process events (an exit after the service counted as started, a
``BACKOFF`` exit before it, ``FATAL``, and a tick a minute) through the event-listener protocol
on its stdin and stdout, applies :class:`~services.crashloop.CrashLoops`, prints one line per
crash loop on its stderr (which ``tfd up`` routes to its own console) and keeps the current
loops in ``RUN_DIR/crash-loops.json`` for ``tfd status``. The file is removed when the watcher
stops, with the stack.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from supervisor import childutils

from common.run_record import RunPaths
from services.crashloop import CrashLoops, crash_loop_line, last_error_line, write_loops

STATES = ("EXITED", "BACKOFF", "FATAL", "RUNNING")
EVENTS = ",".join([*(f"PROCESS_STATE_{state}" for state in STATES), "TICK_60"])


def handle(loops: CrashLoops, now: float, event: str, payload: str) -> str | None:
    """Feed one event to ``loops``; returns the name of a service whose crash loop it begins."""
    if not event.startswith("PROCESS_STATE_"):
        return None
    fields = childutils.get_headers(payload.split("\n", 1)[0])
    name = fields.get("processname", "")
    if event == "PROCESS_STATE_EXITED" and fields.get("expected") == "0":
        return name if loops.on_exit(now, name) else None
    if event == "PROCESS_STATE_BACKOFF":
        return name if loops.on_exit(now, name) else None
    if event == "PROCESS_STATE_FATAL":
        return name if loops.on_fatal(now, name) else None
    if event == "PROCESS_STATE_RUNNING":
        loops.on_running(name)
    return None


def main(run_dir: str) -> int:
    paths = RunPaths(Path(run_dir))
    loops, listener = CrashLoops(), childutils.listener
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        while True:
            headers, payload = listener.wait(sys.stdin, sys.stdout)
            now = time.monotonic()
            began = handle(loops, now, headers.get("eventname", ""), payload)
            current = loops.current(now)
            if began is not None:
                line = crash_loop_line(began, current[began], last_error_line(
                    paths.logs / f"{began}.log"
                ))  # fmt: skip
                print(f"tfd up: {line}", file=sys.stderr, flush=True)
            write_loops(paths.crash_loops, current, paths.logs)
            listener.ok(sys.stdout)
    finally:
        paths.crash_loops.unlink(missing_ok=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
