"""The fail-safe rules by value: the weights version ceiling, the full-disk state."""

from __future__ import annotations

import errno
import socket
from pathlib import Path

import msgpack
import pytest

from bench.harness import free_port
from common import config as cfgmod
from common.diskspace import DiskState, free_bytes, is_disk_full
from common.wire import SCHEMA_VERSION, Throttled, WireError, decode, encode
from services.crashloop import CrashLoops, Loop, crash_loop_line, last_error_line
from services.learner.versions import (
    CeilingError,
    VersionCeiling,
    read_ceiling,
    write_ceiling,
)
from services.upguard import free_space_warning, port_taken
from tests.conftest import tfd


def test_the_ceiling_is_written_a_block_ahead_and_a_start_goes_above_it() -> None:
    rule = VersionCeiling(None, block=4)
    assert rule.first(saved=7, logged=9) is None  # no file: the caller estimates
    assert rule.to_write(0) == 3 and not rule.covers(0)
    rule.written(3)
    assert [rule.to_write(v) for v in (1, 2, 3)] == [None, None, None]
    assert rule.to_write(4) == 7
    assert VersionCeiling(7).first(saved=3, logged=None) == 8
    assert VersionCeiling(7).first(saved=12, logged=9) == 13  # a checkpoint above it (old run)


def test_the_ceiling_file_round_trips_and_a_damaged_one_is_named(tmp_path: Path) -> None:
    path = tmp_path / "weights.version"
    assert read_ceiling(path) is None
    write_ceiling(path, 41)
    assert read_ceiling(path) == 41 and not path.with_name("weights.version.tmp").exists()
    path.write_bytes(b"4\x001")
    with pytest.raises(CeilingError, match="weights.version"):
        read_ceiling(path)


def test_a_full_disk_is_said_once_a_minute_and_once_when_it_is_over() -> None:
    disk = DiskState(log_every_s=60)
    assert disk.full == ""
    first = disk.failed(0.0, "snapshot", free=4096)
    assert first is not None and "snapshot" in first and "4096" in first
    assert disk.failed(30.0, "snapshot", free=0) is None
    assert disk.failed(31.0, "log", free=0) is not None  # another writer: its own line
    assert disk.full == "log,snapshot" and disk.free == 0
    again = disk.failed(61.0, "snapshot", free=0)
    assert again is not None and "still" in again
    assert disk.written(62.0, "snapshot") is not None
    assert disk.written(63.0, "snapshot") is None
    assert disk.full == "log"


def test_disk_full_errors_and_free_bytes(tmp_path: Path) -> None:
    assert is_disk_full(OSError(errno.ENOSPC, "No space left on device"))
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"))
    assert not is_disk_full(ValueError("no"))
    assert free_bytes(tmp_path / "not" / "yet") > 0  # its nearest existing parent


def test_a_throttled_reply_says_why_and_a_reason_it_does_not_know_is_refused() -> None:
    held = Throttled(1, 2, 1000, "disk")
    assert decode(encode(held), Throttled) == held
    body = msgpack.unpackb(encode(held))
    with pytest.raises(WireError, match="throttled.reason"):
        decode(msgpack.packb({**body, "reason": "tired"}), Throttled)
    old = msgpack.packb({**body, "v": SCHEMA_VERSION - 1})
    with pytest.raises(WireError, match="schema version"):  # an older peer: refused, named
        decode(old, Throttled)


def test_a_crash_loop_is_three_exits_in_the_window_however_long_each_run_lasted() -> None:
    loops = CrashLoops(exits=3, window_s=600)
    assert [loops.on_exit(t, "replay") for t in (0.0, 200.0, 400.0)] == [False, False, True]
    assert not loops.on_exit(450.0, "replay")  # the same loop: said once
    assert loops.current(450.0) == {"replay": Loop(exits=4, fatal=False)}
    assert loops.current(1051.0) == {}  # a whole window without an exit: over
    assert not loops.on_exit(0.0, "learner") and loops.current(1.0) == {}
    assert loops.on_fatal(5.0, "router") and loops.current(5.0)["router"].fatal


def test_the_last_error_line_of_a_log(tmp_path: Path) -> None:
    log = tmp_path / "replay.log"
    assert last_error_line(log) == ""
    log.write_text(
        "2026 tfd.replay INFO restored 10 transitions\n"
        "tfd replay: replay.snap: record at offset 35054 fails its checksum\n"
        "(the files are kept; pass --start-empty to start without them)\n"
    )
    assert "fails its checksum" in last_error_line(log)
    line = crash_loop_line("replay", Loop(3, False), last_error_line(log))
    assert line.startswith("replay is in a crash loop: it exited 3 times") and "35054" in line


def test_a_config_error_names_the_key_the_user_set_and_where() -> None:
    out = tfd("config", "show", "--preset", "smoke", "--set", "replay.capacity_transitions=10")
    assert out.returncode != 0
    said = out.stderr.strip().splitlines()[-1]
    assert "--set replay.capacity_transitions=10: replay.capacity_transitions breaks" in said
    assert "preset smoke:" not in said


def test_tfd_up_warns_below_the_free_space_margin(tmp_path: Path) -> None:
    roomy = cfgmod.load(None, None, [f"run.root_dir={tmp_path}", "run.min_free_bytes=0"])
    assert free_space_warning(roomy) is None
    tight = cfgmod.load(None, None, [f"run.root_dir={tmp_path}", f"run.min_free_bytes={2**62}"])
    warning = free_space_warning(tight)
    assert warning is not None and "run.min_free_bytes" in warning


def test_a_taken_port_is_told_apart_from_a_free_one() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert port_taken(f"tcp/127.0.0.1:{port}")
    assert not port_taken(f"tcp/127.0.0.1:{free_port()}")
