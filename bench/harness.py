"""Real ``tfd`` processes on loopback, for the benches and the tests that start services.

Ports are free ones the OS hands out, services are started as ``tfd`` subprocesses and waited for
by their liveliness tokens (never by sleeping), and stopped with SIGTERM so they write their
snapshot or checkpoint. The experience fed to a replay is made of frames rendered by the real
simulator, compressed once, in chunks shaped like an actor's.

Every bench's ``--json`` object starts with a ``meta`` block (:func:`run_meta`): the commit, the
machine and the command line of the run, so a figure kept in ``bench/results/`` and cited in
``docs/benchmarks.md`` always says where it came from.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import platform
import shlex
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
import zenoh

from common.bus import ask_status, session_config
from common.codec import Codec, compress
from common.config import Config, NetworkConfig
from common.wire import Chunk, M, decode

CHUNK_STEPS = 32
EPISODE_CHUNKS = 4  # 128 steps: within world.max_steps of every preset
FramePair = tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]  # (top, fpv)
REPO = Path(__file__).resolve().parents[1]
# the CPU flags that decide a precision's speed (common/precision.py): bf16 needs AMX to be fast
FLAG_PREFIXES = ("avx512", "amx")


class BenchResult(Protocol):
    """What a bench measures: its figures as one JSON-ready dict."""

    def as_dict(self) -> dict[str, Any]: ...


R = TypeVar("R", bound=BenchResult)


def add_json_args(parser: argparse.ArgumentParser) -> None:
    """``--json`` and ``--note``, the same for every bench."""
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--note", default="", metavar="TEXT",
        help="with --json: a remark kept in the result's meta block (e.g. that the machine was "
        "shared with other work)",
    )  # fmt: skip


def print_json(result: dict[str, Any], args: argparse.Namespace) -> None:
    """``result`` as one JSON object, led by this run's :func:`run_meta`."""
    print(json.dumps({"meta": run_meta(args.note), **result}, indent=2))


def print_result(result: R, args: argparse.Namespace, format_report: Callable[[R], str]) -> None:
    """A bench's result: with ``--json`` its ``as_dict()`` (:func:`print_json`), else its report."""
    if args.json:
        print_json(result.as_dict(), args)
    else:
        print(format_report(result))


def run_meta(note: str = "") -> dict[str, Any]:
    """Where a bench's figures come from: the commit, the machine (host name, CPU model, the
    flags of :data:`FLAG_PREFIXES`, cores), torch's version, the UTC date and the exact command
    line; ``note`` is kept when given."""
    model, flags = cpu_model_and_flags()
    meta: dict[str, Any] = {
        "commit": git_commit(),
        "host": socket.gethostname(),
        "cpu": model,
        "cpu_flags": flags,
        "cores": len(os.sched_getaffinity(0)),
        "torch": _version("torch"),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": shlex.join(["tfd", *sys.argv[1:]]),
    }
    if note:
        meta["note"] = note
    return meta


def git_commit() -> str:
    """``git describe --always --dirty`` of the checkout this code runs from, else "unknown"
    (an installed copy, no git)."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=REPO, capture_output=True,
            text=True, timeout=10, check=True,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def cpu_model_and_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> tuple[str, list[str]]:
    """The CPU's model name and its flags that start with one of :data:`FLAG_PREFIXES`, from
    ``cpuinfo`` (Linux); elsewhere :func:`platform.processor` and no flags."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return platform.processor() or "unknown", []
    fields: dict[str, str] = {}
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep and name.strip() not in fields:
            fields[name.strip()] = value.strip()
    flags = sorted(f for f in fields.get("flags", "").split() if f.startswith(FLAG_PREFIXES))
    return fields.get("model name", platform.processor() or "unknown"), flags


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback(port: int) -> str:
    """The Zenoh endpoint of ``port`` on this machine."""
    return f"tcp/127.0.0.1:{port}"


def tfd_argv(*args: str) -> list[str]:
    """The command line of ``tfd ARGS...`` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def held_to(argv: list[str], cpus: Iterable[int]) -> list[str]:
    """``argv`` (a Python command line) run held to ``cpus``: its threads and processes inherit
    the affinity, set before the interpreter starts any of them."""
    assert argv[0] == sys.executable
    on = ", ".join(str(c) for c in sorted(set(cpus)))
    hold = (
        f"import os, sys; os.sched_setaffinity(0, {{{on}}}); "
        "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
    )
    return [sys.executable, "-c", hold, *argv[1:]]


def open_session(port: int) -> zenoh.Session:
    """A peer session (listening nowhere, connecting in the background) to the router or
    service listening on ``port``."""
    return zenoh.open(session_config(NetworkConfig(mode="peer", connect=loopback(port))))


def wait_alive(session: zenoh.Session, key: str, timeout_s: float = 60.0) -> None:
    """Return once the liveliness token ``key`` is seen; ``TimeoutError`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not any(r.ok is not None for r in session.liveliness().get(key, timeout=1)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{key} never became alive in {timeout_s:g} s")
        time.sleep(0.1)


def query_status(
    session: zenoh.Session, key: str, expected: type[M], timeout_s: float = 2.0
) -> M | None:
    """A service's status reply (an ``expected`` message), or None when it does not answer in
    time. Asked as ``tfd status`` asks (DROP, ahead of experience: common/bus.py)."""
    for reply in ask_status(session, key, timeout_s):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expected)
    return None


def stop(*procs: subprocess.Popen[Any], timeout_s: float = 60.0) -> list[int]:
    """SIGTERM to each (the clean stop of every service), then their exit codes."""
    for proc in procs:
        proc.send_signal(signal.SIGTERM)
    return [proc.wait(timeout=timeout_s) for proc in procs]


def render_frames(config: Config, count: int, seed: int = 0) -> list[FramePair]:
    """``count`` (top, fpv) frame pairs from random play in the real simulator."""
    from services.actor.env import MultiRobotEnv

    env = MultiRobotEnv(config.world, config.reward)
    rng = np.random.default_rng(seed)
    frames: list[FramePair] = []
    try:
        env.reset(seed=seed)
        while len(frames) < count:
            if not env.agents:
                env.reset()
            obs, *_ = env.step({a: int(rng.integers(3)) for a in env.agents})
            frames += [(o["top"], o["fpv"]) for o in obs.values()]
    finally:
        env.close()
    return frames[:count]


def compress_pairs(frames: list[FramePair], codec: Codec) -> list[tuple[bytes, bytes]]:
    return [(compress(top, codec), compress(fpv, codec)) for top, fpv in frames]


def chunks(blobs: list[tuple[bytes, bytes]], count: int, actor: int) -> list[Chunk]:
    """``count`` consecutive chunks of one robot, cycling through ``blobs``, in episodes of
    :data:`EPISODE_CHUNKS` chunks (the last one truncated, as at an episode's step limit); each
    carries the ``min(first_step, 3) + 1`` frames its first stacks need, as an actor's do."""
    out = []
    for seq in range(count):
        first = (seq % EPISODE_CHUNKS) * CHUNK_STEPS
        context = min(first, 3) + 1
        t0 = seq * CHUNK_STEPS  # the robot's steps so far: which blobs it shows
        idx = [(t0 + j) % len(blobs) for j in range(-context + 1, CHUNK_STEPS + 1)]
        fields: dict[str, Any] = {
            "actor": actor, "seq": seq, "robot": 0, "episode": seq // EPISODE_CHUNKS,
            "first_step": first, "top": [blobs[i][0] for i in idx],
            "fpv": [blobs[i][1] for i in idx], "actions": np.zeros(CHUNK_STEPS, np.uint8),
            "rewards": np.zeros(CHUNK_STEPS, np.float32),
            "terminal": np.zeros(CHUNK_STEPS, bool),
            "truncated": seq % EPISODE_CHUNKS == EPISODE_CHUNKS - 1,
        }  # fmt: skip
        out.append(Chunk(**fields))
    return out
