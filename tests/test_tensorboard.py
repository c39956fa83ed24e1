"""TensorBoard event files written by hand (common/tensorboard.py) and by the run record, read back
with TensorBoard's own reader."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from common import config as cfgmod
from common.run_record import EpisodeRow, LearnerRow, RunPaths, RunRecord
from common.tensorboard import EventWriter, crc32c, masked_crc, record
from common.wire import EpisodeEnd
from tests.conftest import tensorboard_scalars


def test_crc32c_and_the_record_frame() -> None:
    assert crc32c(b"123456789") == 0xE3069283  # the check value of CRC-32C
    assert crc32c(b"") == 0
    framed = record(b"abc")
    assert struct.unpack("<Q", framed[:8])[0] == 3 and framed[12:15] == b"abc"
    assert struct.unpack("<I", framed[8:12])[0] == masked_crc(framed[:8])
    assert struct.unpack("<I", framed[15:])[0] == masked_crc(b"abc")


def test_scalars_read_back_by_tensorboard(tmp_path: Path) -> None:
    writer = EventWriter(tmp_path / "run")
    for step in (0, 10, 300, 2**40):
        writer.scalars(step, {"a/x": step / 10, "a/none": None, "b": -1.5})
    writer.close()
    second = EventWriter(tmp_path / "run")  # a resumed writer: a file beside the first
    second.scalars(2**40 + 1, {"a/x": 7.0})
    second.close()
    assert second.path.name.startswith("events.out.tfevents.") and second.path != writer.path
    got = tensorboard_scalars(tmp_path / "run")
    assert set(got) == {"a/x", "b"}  # None is left out
    assert [s for s, _ in got["a/x"]] == [0, 10, 300, 2**40, 2**40 + 1]
    assert got["a/x"][2][1] == pytest.approx(30.0) and got["b"][0][1] == -1.5
    with pytest.raises(ValueError, match="step must be >= 0"):
        EventWriter(tmp_path / "other").scalars(-1, {"a": 1.0})


def test_the_run_record_writes_episodes_and_learner_rows(tmp_path: Path) -> None:
    config = cfgmod.load("smoke", overrides=[f"run.root_dir={tmp_path}", "run.name=r"])
    record = RunRecord(config, fresh=True, incarnation=1)
    for k in range(5):
        end = EpisodeEnd(0, k, 1, float(k), k % 2 == 0, 0, 20, 20 * (k + 1))
        record.episode(EpisodeRow(k + 1, end, float(k), 0.5))
    record.learner(LearnerRow(update=7))  # the learner service's start line: no figures
    record.learner(LearnerRow(update=100, loss=0.25, mean_q=3.0, updates_per_s=9.0,
                              replay_size=4000, lag_versions_p95=2.0))  # fmt: skip
    record.close()
    got = tensorboard_scalars(RunPaths(tmp_path / "r").dir)
    assert got["train/successes_last_100"] == [(20, 1), (40, 1), (60, 2), (80, 2), (100, 3)]
    assert [v for _, v in got["train/score"]] == [0, 1, 2, 3, 4]
    assert got["train/epsilon"][0] == (20, 0.5)
    assert got["learner/loss"] == [(100, 0.25)] and got["learner/replay_size"] == [(100, 4000)]
    assert got["learner/mean_q"] == [(100, 3.0)] and got["learner/lag_versions_p95"] == [(100, 2)]
    assert "learner/lag_s_p95" not in got  # not measured, not written

    # reopened, the rolling count goes on from the record; fresh, the old files go
    again = RunRecord(config, fresh=False, incarnation=2)
    again.episode(EpisodeRow(6, EpisodeEnd(0, 5, 1, 0.0, True, 0, 20, 120), 6.0))
    again.close()
    assert tensorboard_scalars(tmp_path / "r")["train/successes_last_100"][-1] == (120, 4)
    assert len(RunPaths(tmp_path / "r").events()) == 2
    RunRecord(config, fresh=True, incarnation=3).close()
    assert len(RunPaths(tmp_path / "r").events()) == 1
    assert not tensorboard_scalars(tmp_path / "r")
    assert (tmp_path / "r" / "learner.jsonl").read_text() == ""


def test_the_files_of_one_process_sort_in_the_order_they_were_made(tmp_path: Path) -> None:
    """TensorBoard reads a folder's event files in name order: a resumed run's must come after
    the old ones, however many writers the process made before (past 9, past 99)."""
    made = []
    for _ in range(120):
        writer = EventWriter(tmp_path)
        made.append(writer.path.name)
        writer.close()
    assert sorted(made) == made
