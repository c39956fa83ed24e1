"""``tfd status --watch``: the status table of a run started anywhere (another host, Ray,
Slurm), asked again every ``run.progress_s`` through one Zenoh session and redrawn: in place on
a terminal (the screen cleared), as blocks of plain lines with the time elsewhere. Each row
says when its service was last heard from, and a silent one is named by the rule of
:mod:`services.heard` (not answering, unreachable once Zenoh's lease has passed, gone)."""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any, TextIO

import zenoh

from common.bus import session_config
from common.config import Config
from common.wire import Keys
from services.heard import Hearing
from services.up import format_status, read_status

CLEAR = "\x1b[H\x1b[J"  # cursor home, clear to the end of the screen


def watched(s: dict[str, Any], hearing: Hearing, now: float) -> dict[str, Any]:
    """A reading with the watch's memory: ``heard`` per service (its row's text), and the
    services not answering now named by what their silence means."""
    hearing.on_status(now, set(s["alive"]), set(s["heard_s"]), s["heard_s"])
    return {**s, "heard": {name: row.text() for name, row in hearing.rows(now).items()}}


def draw(out: TextIO, tty: bool, text: str) -> None:
    stamp = time.strftime("%H:%M:%S")
    out.write(f"{CLEAR}{stamp}\n{text}\n" if tty else f"--- {stamp}\n{text}\n")
    out.flush()


def watch(config: Config, every_s: float, stop: threading.Event, as_json: bool = False) -> int:
    """Until ``stop``: the run's status every ``every_s``.

    Raises:
        zenoh.ZError: the router cannot be reached (no router there, or the login refused).
    """
    conf = session_config(config.network)
    lease_ms = json.loads(conf.get_json("transport/link/tx/lease"))
    hearing = Hearing(lease_s=float(lease_ms) / 1000)
    keys = Keys(config.run.name)
    tty = sys.stdout.isatty() and not as_json
    with zenoh.open(conf) as session:
        next_at = time.monotonic()
        while not stop.wait(max(0.0, next_at - time.monotonic())):
            next_at = max(next_at + every_s, time.monotonic())
            s = watched(read_status(session, keys), hearing, time.monotonic())
            draw(sys.stdout, tty, json.dumps(s) if as_json else format_status(s))
    return 0
