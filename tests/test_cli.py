"""The `tfd` command as a user runs it: a real subprocess."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.config import load as load_config
from services.cli import build_parser
from tests.conftest import tfd


def torch_cuda() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def command_parsers(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every command and sub-command under ``parser`` (itself first), each with its parser."""
    parser.format_help()  # a command's module adds its options when its parser is first used
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from command_parsers(sub, (*path, name))


PARSERS = dict(command_parsers(build_parser()))


def test_the_walk_reaches_every_command_and_sub_command() -> None:
    names = {" ".join(path) for path in PARSERS}
    assert {"preview", "up", "router", "status", "replay", "actor", "learner", "viewer"} <= names
    assert {"train", "eval", "report", "logs", "config show", "config presets"} <= names
    benches = {"bench env", "bench learner", "bench replay", "bench e2e", "bench viewer"}
    assert benches | {"bench learn", "bench docs"} <= names
    assert "auth init" in names
    assert {"slurm script", "slurm submit", "slurm job", "slurm actor"} <= names
    assert {"ray up", "ray scale", "ray down"} <= names
    # tfd, its commands, config's, bench's, auth's, slurm's, ray's
    assert len(names) == 1 + 18 + 2 + 7 + 1 + 4 + 3


@pytest.mark.parametrize("path", list(PARSERS), ids=lambda path: " ".join(path) or "tfd")
def test_help_of_every_command(path: tuple[str, ...]) -> None:
    out = tfd(*path, "--help")
    assert out.returncode == 0, out.stderr
    assert "usage: tfd" in out.stdout and len(out.stdout) > 200
    assert out.stdout.startswith(" ".join(("usage: tfd", *path)))
    options = [option for action in PARSERS[path]._actions for option in action.option_strings]
    assert options and [o for o in options if o not in out.stdout] == []


def test_train_needs_local_and_takes_a_run_name() -> None:
    out = tfd("train", "--run", "named")
    assert out.returncode == 2 and "give --local" in out.stderr
    assert "Traceback" not in out.stderr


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
    line = next(ln for ln in listing.splitlines() if ln.startswith("paper-4-tfdueling "))
    assert line.split(maxsplit=1)[1].startswith("Table 1, Fig. 6(c, f), Fig. 8: TFDueling with 4")
    assert len({ln.index(ln.split()[1]) for ln in listing.splitlines()}) == 1  # one column


def test_eval_json_names_variant_robots_and_checkpoint(tmp_path: Path) -> None:
    from common import config as cfgmod
    from services.learner import checkpoint
    from services.learner.update import Learner

    saved = cfgmod.load(preset="smoke", overrides=["learner.variant=tfddqn"])
    path = tmp_path / "untrained.safetensors"
    checkpoint.save(path, Learner(saved.learner), {"global_step": 0}, cfgmod.to_toml(saved))
    # the world evaluated is the --set one (2 robots), not the checkpoint's (1 robot)
    world = ["--preset", "smoke", "--set", "world.num_robots=2", "--set", "world.max_steps=5"]
    out = tfd("eval", "--checkpoint", str(path), "--episodes", "2", "--json", *world)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert (data["variant"], data["robots"], data["checkpoint"]) == ("tfddqn", 2, str(path))
    assert data["episodes"] == 2 and len(data["cumulative"]) == 2
    assert data["successes"] == data["cumulative"][-1]


def test_eval_epsilon_defaults_to_the_config(tmp_path: Path) -> None:
    from common import config as cfgmod
    from services.learner import checkpoint
    from services.learner.update import Learner

    short = ["world.max_steps=5"]
    saved = cfgmod.load(preset="smoke", overrides=[*short, "exploration.eval_epsilon=0.5"])
    path = tmp_path / "untrained.safetensors"
    checkpoint.save(path, Learner(saved.learner), {"global_step": 0}, cfgmod.to_toml(saved))
    run = ("eval", "--checkpoint", str(path), "--episodes", "1")
    out = tfd(*run)  # the checkpoint's saved config
    assert out.returncode == 0, out.stderr
    assert "(epsilon 0.5)" in out.stdout
    out = tfd(*run, "--set", short[0], "--set", "exploration.eval_epsilon=0.25")
    assert "(epsilon 0.25)" in out.stdout, out.stderr
    out = tfd(*run, "--epsilon", "0.125")
    assert "(epsilon 0.125)" in out.stdout, out.stderr


def test_bench_env_json_shape() -> None:
    out = tfd("bench", "env", "--robots", "1", "2", "--steps", "5", "--rounds", "1", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    for n in ("1", "2"):
        row = data["robots"][n]
        assert row["steps_per_s"] > 0 and row["bare_steps_per_s"] > 0
        assert row["ratio"] == pytest.approx(row["steps_per_s"] / row["bare_steps_per_s"], rel=1e-3)
        assert isinstance(row["reset_ms"], float)


def test_bench_learner_json_shape() -> None:
    args = ("bench", "learner", "--updates", "1", "--rounds", "1", "--fill", "50", "--json")
    out = tfd(*args, "--set", "learner.batch_size=4", "--batch-sizes", "2,4")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert set(data["updates_per_s"]) == {"tfdueling", "tfddqn", "tfdqn", "tdueling", "fdueling"}
    assert all(rate > 0 for rate in data["updates_per_s"].values())
    # learner.batch_size first, then each further --batch-sizes one (4 is not timed twice)
    assert data["batch_size"] == 4 and list(data["updates_per_s_by_batch"]) == ["4", "2"]
    assert data["updates_per_s_by_batch"]["4"] == data["updates_per_s"]
    assert set(data["updates_per_s_by_batch"]["2"]) == set(data["updates_per_s"])
    assert len(data["tfdueling_settings_per_s"]) == 3
    assert data["ratio"] == pytest.approx(
        data["full_step_per_s"] / data["bare_update_per_s"], rel=1e-2
    )


def test_bench_e2e_refuses_a_bad_count_before_starting_anything() -> None:
    for flags, says in [
        (["--weights-trials", "0"], "--weights-trials 0: at least 1"),
        (["--envs", "0"], "--envs '0': whole numbers 1-64"),
    ]:
        out = tfd("bench", "e2e", *flags, timeout=60)
        assert out.returncode == 2 and says in out.stderr, out.stderr
    out = tfd("bench", "learner", "--batch-sizes", "32,0", timeout=60)
    assert out.returncode == 2 and "--batch-sizes '32,0': whole numbers" in out.stderr, out.stderr


@pytest.mark.skipif(torch_cuda(), reason="torch sees a CUDA device here: the bench would run")
@pytest.mark.parametrize(
    ("key", "mode"),  # --hosts: the check comes before the namespaces' root check
    [("actor.device", []), ("learner.device", ["--hosts", "2"])],
)
def test_bench_e2e_refuses_a_missing_gpu_before_starting_anything(
    key: str, mode: list[str]
) -> None:
    out = tfd("bench", "e2e", *mode, "--set", f"{key}=cuda", timeout=60)
    assert out.returncode == 2, out.stderr
    assert f"config error: {key} = 'cuda', but torch" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and "bench e2e:" not in out.stderr, out.stderr


def test_bench_e2e_json_shape() -> None:
    args = ["--preset", "smoke", "--steps", "30", "--updates", "3", "--lag-seconds", "0",
            "--weights-trials", "4", "--json"]  # fmt: skip
    out = tfd("bench", "e2e", *args, timeout=400)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert len(data["actor_steps_per_s"]["2"]) == 2 and data["actor_ratio"]["1"] > 0
    step = data["actor_step_ms"]
    assert step["env"] > 0 and step["policy"] > 0 and 0 < data["actor_ratio_bound"] < 1
    assert data["learner_ratio"] > 0 and len(data["weights_ms"]) == 4
    assert 0 < data["weights_first_ms"] < 30_000  # reported apart, not dropped
    # each reached every actor before every actor had applied it (the actors' own clocks)
    assert all(
        0 < a <= w for a, w in zip(data["weights_arrived_ms"], data["weights_ms"], strict=True)
    )
    assert len(data["weights_arrived_ms"]) == 4
    forward = data["policy_ms_per_sample"]
    assert set(forward) == {"contiguous_fp32", "channels_last_fp32", "channels_last_bf16"}
    assert data["policy_device"] == "cpu"  # actor.device, where the forward was timed
    batches = {"1", "2", "4", "8", "16"}  # smoke: actor.compile off, no compiled settings
    assert all(set(v) == batches and min(v.values()) > 0 for v in forward.values())
    assert data["lag"] == {}  # --lag-seconds 0 skips the fresh-experience phase
    keys = {"1/off", "2/off", "2/on", "4/off", "4/on", "8/off", "8/on"}
    assert set(data["envs_ratio"]) == set(data["envs_bare_steps_per_s"]) == keys
    robots = load_config(preset="smoke").world.num_robots
    for key, ratio in data["envs_ratio"].items():  # against the baseline measured around it
        robot_steps = data["envs_robot_steps_per_s"][key]
        assert ratio == pytest.approx(robot_steps / robots / data["envs_bare_steps_per_s"][key])
    # overlap off, with a second core: the baseline steps beside the actor; else it is timed
    # around it; and K bare simulators stepped in turn, timed alike (steps/s of each)
    two_cores = len(os.sched_getaffinity(0)) >= 2
    beside = {k for k in keys if k.endswith("/off")} if two_cores else set()
    assert {k for k, how in data["envs_baseline"].items() if how == "beside"} == beside
    assert set(data["envs_bare_k_steps_per_s"]) == keys
    assert all(rate > 0 for rate in data["envs_bare_k_steps_per_s"].values())


def test_a_bench_actor_that_fails_is_named_with_the_end_of_its_log(tmp_path: Path) -> None:
    """A real ``tfd actor`` refused at start (a bad key): the bench says so, with its log."""
    from bench.e2e_bench import actors_rates

    with pytest.raises(RuntimeError) as failed:
        actors_rates(["--set", "actor.bogus=1"], str(tmp_path), 9, 1, 5)
    said = str(failed.value)
    assert "exited with status 2 and no counters" in said, said
    assert "unknown key actor.bogus" in said and str(tmp_path / "bench-actor-0.log") in said
