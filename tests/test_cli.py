"""The `tfd` command as a user runs it: a real subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest


def tfd(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.mark.parametrize(
    "args", [(), ("preview",), ("config",), ("config", "show"), ("bench",), ("bench", "env")]
)
def test_help_of_every_command(args: tuple[str, ...]) -> None:
    out = tfd(*args, "--help")
    assert out.returncode == 0, out.stderr
    assert "usage: tfd" in out.stdout and len(out.stdout) > 200


def test_preview_writes_a_labelled_sheet(tmp_path: Path) -> None:
    path = tmp_path / "sheet.png"
    out = tfd("preview", "--out", str(path), "--robots", "3", "--seed", "2")
    assert out.returncode == 0, out.stderr
    assert "3 robots" in out.stdout
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] >= 3 * 256 and image.shape[1] > 512 + 2 * 256
    top_view = image[28 : 28 + 512, 12 : 12 + 512].astype(int)
    assert top_view.std() > 10  # a scene, not a blank box
    b, r = top_view[..., 0], top_view[..., 2]
    assert np.mean(r - b) > 20  # the colour render: sand floor
    tile = image[28 : 28 + 256, 536 : 536 + 256].astype(int)
    assert np.array_equal(tile[..., 0], tile[..., 2])  # the network inputs: grayscale


def test_bad_preset_and_key_are_clear_errors(tmp_path: Path) -> None:
    out = tfd("preview", "--out", str(tmp_path / "x.png"), "--preset", "nope")
    assert out.returncode == 2 and "unknown preset 'nope'" in out.stderr
    out = tfd("config", "show", "--set", "world.num_robots=12")
    assert out.returncode == 2 and "world.num_robots must be between 1 and 8" in out.stderr
    assert "Traceback" not in out.stderr


def test_config_show_and_presets() -> None:
    out = tfd("config", "show", "--preset", "paper-3", "--set", "learner.variant=tdueling")
    assert out.returncode == 0, out.stderr
    assert "num_robots = 3" in out.stdout and 'variant = "tdueling"' in out.stdout
    listing = tfd("config", "presets").stdout
    assert all(name in listing for name in ("paper-2", "paper-3", "paper-4", "smoke"))


def test_bench_env_json_shape() -> None:
    out = tfd("bench", "env", "--robots", "1", "2", "--steps", "5", "--rounds", "1", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    for n in ("1", "2"):
        row = data["robots"][n]
        assert row["steps_per_s"] > 0 and row["bare_steps_per_s"] > 0
        assert row["ratio"] == pytest.approx(row["steps_per_s"] / row["bare_steps_per_s"], rel=1e-3)
        assert isinstance(row["reset_ms"], float)
