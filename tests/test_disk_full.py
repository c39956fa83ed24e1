"""A full disk is a state, not a crash: a replay and a learner whose run folder is a small tmpfs
filled to the last byte keep running, refuse inserts with the reason "disk" (wait and resend,
not an outage), name what they cannot write in their status, leave no half-written file
behind, and resume by themselves (snapshots and checkpoints included) once space is back.

Needs root (it mounts the tmpfs); the mount is undone whatever happens."""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from bench.harness import free_port
from common.bus import ReplayClient, ThrottledError, session_config
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import Keys, LearnerStatus, ReplayStatus
from tests.test_learner_service import learner_args, status_of, stop_all, wait_for
from tests.test_replay_service import RUN, Service, chunk, wait_alive

KEYS = Keys(RUN)
TMPFS_MB = 128  # room for three checkpoints (previous, current, the next one written)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs of :data:`TMPFS_MB` MB mounted for this test, unmounted after it."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "disk"
    mount.mkdir()
    subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={TMPFS_MB}m", "tmpfs", str(mount)], check=True
    )
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path) -> Path:
    """Write a ballast file until the disk refuses another byte; returns it."""
    ballast = disk / "ballast"
    with open(ballast, "wb", buffering=0) as f:
        for block in (1 << 20, 1 << 12, 1):
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * block)
    return ballast


def replay_status(s: zenoh.Session) -> ReplayStatus | None:
    return status_of(s, KEYS.status("replay"), ReplayStatus)


def learner_status(s: zenoh.Session) -> LearnerStatus | None:
    return status_of(s, KEYS.status("learner"), LearnerStatus)


def leftovers(paths: RunPaths) -> list[str]:
    """Temporary files and empty log segments: what a failed write must not leave."""
    tmp = [p.name for p in paths.dir.glob("*.tmp")]
    empty = [p.name for p in paths.replay_log.glob("*.seg") if p.stat().st_size == 0]
    return tmp + empty


def test_a_full_disk_is_a_state_the_services_say_and_leave(
    tmp_path: Path, small_disk: Path
) -> None:
    port, paths = free_port(), RunPaths(small_disk / RUN)
    replay = Service(tmp_path, port)  # its log outside the full disk, its run folder on it
    root = ["--set", f"run.root_dir={small_disk}"]
    replay.start(*root, "--set", "replay.snapshot_interval_s=1")
    logs = tmp_path / "learner.log"
    every_s = ["--set", "learner.checkpoint_interval_s=1"]
    learner = [*learner_args(port, tmp_path), *root, *every_s]
    procs: list[subprocess.Popen[bytes]] = []
    conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
    try:
        with zenoh.open(conf) as s:
            wait_alive(s)
            client = ReplayClient(s, KEYS, timeout_s=10)
            for actor in range(12):
                assert client.insert(chunk(actor, 0, 0, 16, base=actor)).stored == 16
            with open(logs, "ab") as log:
                procs.append(subprocess.Popen(learner, stdout=log, stderr=log))
            wait_for(paths.checkpoint.exists, 120, "no checkpoint before the fill")
            ballast = fill(small_disk)

            stored, seq = 12 * 16, 1
            while True:  # the log's last page of the tmpfs may take a few more
                assert seq < 150, "the replay kept logging on a full disk"
                try:
                    stored += client.insert(chunk(0, seq, 15 + seq, 1, base=0)).stored
                except ThrottledError as exc:  # answered, and why: not an outage
                    assert exc.reason == "disk"
                    break
                seq += 1

            def full() -> bool:
                r, learner_st = replay_status(s), learner_status(s)
                return (
                    r is not None and {"log", "snapshot"} <= set(r.disk_full.split(","))
                    and learner_st is not None and "checkpoint" in learner_st.disk_full
                )  # fmt: skip

            wait_for(full, 60, "the services did not say the disk is full")
            status = replay_status(s)
            assert status is not None and 0 <= status.free_bytes < 1 << 20
            assert replay.proc is not None and replay.proc.poll() is None
            assert procs[0].poll() is None
            assert leftovers(paths) == []
            ballast.unlink()

            assert client.insert(chunk(0, seq, 15 + seq, 1, base=0)).stored == 1  # resent

            def cleared() -> bool:
                r, learner_st = replay_status(s), learner_status(s)
                return (
                    r is not None and r.disk_full == ""
                    and learner_st is not None and learner_st.disk_full == ""
                )  # fmt: skip

            wait_for(cleared, 120, "the services did not resume writing")
            assert client.status().size == stored + 1
    finally:
        stop_all(procs, replay, logs)
    assert replay.proc is not None and replay.proc.returncode == 0
    text = replay.log.read_text()
    assert "disk full: cannot write the log" in text and "stopped: snapshot of" in text
    assert "handler failed" not in text
    assert leftovers(paths) == []
