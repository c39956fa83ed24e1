"""A replay log segment damaged in the middle (bytes flipped in a real file written by a real,
SIGKILLed replay): the start stops and names the file, the offset and both remedies; with
``replay.log_recovery = "keep-before-damage"`` the replay serves every record before the
damage, moves the damaged segment aside and says what is lost."""

from __future__ import annotations

import signal
from pathlib import Path

import zenoh

from bench.harness import free_port
from common.bus import ReplayClient, session_config
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import Keys
from services.replay.log import LogReader, segment_numbers, segment_path
from tests.test_replay_service import RUN, Service, chunk, wait_alive

KEYS = Keys(RUN)


def test_a_log_damaged_in_the_middle_keeps_what_came_before_when_asked(tmp_path: Path) -> None:
    replay, paths = Service(tmp_path, free_port()), RunPaths(tmp_path / RUN)
    replay.start()
    conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{replay.port}"))
    with zenoh.open(conf) as s:
        wait_alive(s)
        client = ReplayClient(s, KEYS, timeout_s=10)
        for actor in range(6):
            assert client.insert(chunk(actor, 0, 0, 16, base=actor)).stored == 16
    assert replay.proc is not None
    replay.proc.send_signal(signal.SIGKILL)  # no snapshot: everything is in the log
    replay.proc.wait(timeout=30)
    (number,) = segment_numbers(paths.replay_log)
    segment = segment_path(paths.replay_log, number)
    offsets = [record.offset for record in LogReader(paths.replay_log)]
    assert len(offsets) == 6
    raw = bytearray(segment.read_bytes())
    for k in range(8):  # inside the fourth record's payload
        raw[offsets[3] + 20 + k] ^= 0xFF
    segment.write_bytes(bytes(raw))

    replay.start()
    assert replay.proc.wait(timeout=60) == 2
    said = replay.log.read_text()
    assert f"{segment}: record at offset {offsets[3]} fails its checksum" in said
    assert "replay.log_recovery=keep-before-damage" in said

    replay.start("--set", "replay.log_recovery=keep-before-damage")
    try:
        with zenoh.open(conf) as s:
            wait_alive(s)
            assert ReplayClient(s, KEYS, timeout_s=10).status().size == 3 * 16
    finally:
        assert replay.stop() == 0
        print(replay.log.read_text(errors="replace"))
    assert "LOST what the damaged segment held after it" in replay.log.read_text()
    (aside,) = paths.replay_damaged.glob(f"*/replay/{segment.name}")
    assert aside.read_bytes() == bytes(raw)  # kept as it was, out of the way
