"""Whole stacks under ``tfd up`` that a hostile operator starts twice, damages, and stops.

- One run, one set of services: a second ``tfd up`` of a running run (the same folder, or
  another folder behind the same router port), and another run on a taken router port, are
  refused before anything is written; a second learner of the run refuses to start.
- The actors stop together: every actor has begun its stop before the first one has ended.
- A replay whose snapshot is damaged crash-loops: ``tfd status`` (text and ``--json``) and the
  console name it with the last error line of its log; ``tfd up --start-empty`` sets the
  damaged file aside and the stack comes up.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import pytest

from bench.harness import free_port
from common import config as cfgmod
from common.run_record import RunPaths
from services.replay import snapshot
from services.replay.storage import FrameStore
from services.up import status
from tests.conftest import tfd
from tests.test_replay_service import chunk
from tests.test_up import QUICK, wait_for

pytestmark = pytest.mark.cluster
STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})")


class Stack:
    """``tfd up --preset smoke`` of ``run`` under ``root`` on router ``endpoint``, its console
    appended to ``root/<run>-up.log`` (opened for appending, as a terminal takes lines)."""

    def __init__(self, root: Path, run: str, endpoint: str, actors: int, *flags: str) -> None:
        self.root, self.run, self.endpoint = root, run, endpoint
        self.overrides = [f"run.root_dir={root}", "viewer.enabled=false", *QUICK]
        self.args = ["up", "--preset", "smoke", "--run", run, "--actors", str(actors), *flags]
        self.args += ["--connect", endpoint, *(f"--set={item}" for item in self.overrides)]
        self.log = root / f"{run}-up.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.config = cfgmod.load(
            "smoke", None, [*self.overrides, f"run.name={run}", f"network.connect={endpoint}"]
        )

    def start(self) -> Stack:
        with open(self.log, "ab") as out:
            argv = [sys.executable, "-m", "services.cli", *self.args]
            self.proc = subprocess.Popen(argv, stdout=out, stderr=out)
        return self

    def again(self, *changes: str) -> subprocess.CompletedProcess[str]:
        """The same ``tfd up`` in the foreground with ``changes`` (``--set`` items)."""
        return tfd(*self.args, *(f"--set={item}" for item in changes), timeout=120)

    def stop(self) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=120)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            print(self.log.read_text(errors="replace"))

    def status_args(self) -> list[str]:
        """``tfd status`` of this stack, as a user on its host types it."""
        return ["status", "--run", self.run, "--connect", self.endpoint,
                "--set", f"run.root_dir={self.root}"]  # fmt: skip

    @property
    def paths(self) -> RunPaths:
        return RunPaths(self.root / self.run)


def stamp(line: str) -> datetime:
    match = STAMP.match(line)
    assert match is not None, line
    return datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f")


def stop_times(paths: RunPaths, actors: int) -> tuple[list[datetime], list[datetime]]:
    """When each actor began its stop (its own log) and when supervisord saw it stopped."""
    began = []
    for k in range(actors):
        lines = (paths.logs / f"actor-{k}.log").read_text().splitlines()
        began.append(stamp(next(line for line in lines if "stopping: delivering" in line)))
    sup = (paths.dir / "supervisord.log").read_text().splitlines()
    ended = [stamp(line) for line in sup if re.search(r"stopped: actor-\d+ ", line)]
    return began, ended


def damaged_snapshot(paths: RunPaths) -> None:
    """A real snapshot of 64 transitions with 16 bytes flipped in its middle."""
    paths.dir.mkdir(parents=True)
    store = FrameStore(40_000, 4)
    for actor in range(4):
        store.insert_chunk(chunk(actor, 0, 0, 16, base=actor))
    snapshot.write(paths.replay_snapshot, store)
    data = bytearray(paths.replay_snapshot.read_bytes())
    for k in range(16):
        data[len(data) // 2 + k] ^= 0xFF
    paths.replay_snapshot.write_bytes(bytes(data))


def refusals(stack: Stack, tmp_path: Path) -> None:
    """A second ``tfd up`` of the running run (here, and from another folder behind its router
    port) and another run on that port: refused, nothing written."""
    written = {p: p.read_bytes() for p in (stack.paths.config, stack.paths.supervisord_conf)}
    same = stack.again()
    assert same.returncode == 1 and "is already up from" in same.stderr, same.stderr
    elsewhere = stack.again(f"run.root_dir={tmp_path / 'other'}")
    assert elsewhere.returncode == 1, elsewhere.stderr
    assert "already running behind the router" in elsewhere.stderr
    other_run = Stack(tmp_path, "two", stack.endpoint, 1).again()
    assert other_run.returncode == 1 and "port at" in other_run.stderr, other_run.stderr
    assert "is taken" in other_run.stderr
    assert {p: p.read_bytes() for p in written} == written  # nothing rewritten
    assert not (tmp_path / "other").exists() and not (tmp_path / "two").exists()


def test_a_damaged_stack_started_twice_is_named_refused_stopped_and_recovered(
    tmp_path: Path,
) -> None:
    endpoint, actors = f"tcp/127.0.0.1:{free_port()}", 2
    stack = Stack(tmp_path, "damaged", endpoint, actors)
    damaged_snapshot(stack.paths)
    stack.start()
    try:
        alive = {"learner/0", *(f"actor/{k}" for k in range(actors))}
        looping = wait_for(
            lambda: status(stack.config),
            lambda s: "replay" in s.get("crash_loops", {}) and alive <= set(s["alive"]), 240,
            "tfd status never named the replay's crash loop",
        )  # fmt: skip
        second_learner = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "learner", "--config",
             str(stack.paths.config), "--set", f"network.connect={endpoint}"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        assert "checksum" in looping["crash_loops"]["replay"]["last_error"]
        text = tfd(*stack.status_args())
        assert "replay is in a crash loop: " in text.stdout and "checksum" in text.stdout
        as_json = json.loads(tfd(*stack.status_args(), "--json").stdout)
        assert "checksum" in as_json["crash_loops"]["replay"]["last_error"]
        refusals(stack, tmp_path)
        out, _ = second_learner.communicate(timeout=120)
        assert second_learner.returncode == 1, out.decode()
        assert b"another learner of run 'damaged' is alive" in out, out.decode()

        assert stack.stop() == 0
        assert "tfd up: replay is in a crash loop: " in stack.log.read_text()
        assert not stack.paths.crash_loops.exists()  # gone with the stack
        began, ended = stop_times(stack.paths, actors)
        assert len(ended) == actors
        assert max(began) < min(ended), f"actors stopped one after another: {began} / {ended}"

        empty = Stack(tmp_path, "damaged", endpoint, 0, "--start-empty").start()
        stack = empty
        wait_for(
            lambda: status(empty.config), lambda s: "replay/0" in s["alive"], 240,
            "the replay did not start empty",
        )  # fmt: skip
        aside = list(empty.paths.replay_damaged.glob("*/replay.snap"))
        assert len(aside) == 1 and not empty.paths.replay_snapshot.exists()
        assert status(empty.config).get("crash_loops") == {}
        assert empty.stop() == 0
    finally:
        if stack.proc is not None and stack.proc.poll() is None:
            stack.stop()
