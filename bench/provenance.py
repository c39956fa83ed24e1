"""Where a benchmark's figures came from, kept beside them: the commit (and whether the work
tree differed from it), the host, its CPU model, cores and flags, the date. A figure without its
machine and code cannot be compared with a later one."""

from __future__ import annotations

import datetime
import os
import platform
import socket
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _git(*args: str) -> str:
    try:
        out = subprocess.run(
            ["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def _cpuinfo() -> dict[str, str]:
    """The first processor's ``model name`` and ``flags`` of /proc/cpuinfo (empty elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    found: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key = key.strip()
        if sep and key in ("model name", "flags") and key not in found:
            found[key] = value.strip()
    return found


def provenance() -> dict[str, object]:
    """Commit, work-tree state, host, CPU and date (UTC) of this run."""
    cpu = _cpuinfo()
    return {
        "commit": _git("rev-parse", "HEAD") or "unknown",
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "host": socket.gethostname(),
        "cpu": cpu.get("model name", platform.processor() or "unknown"),
        "cores": os.cpu_count(),
        "cpu_flags": cpu.get("flags", "").split(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
