"""`tfd train --local` and `tfd eval` end to end on the smoke preset, as real subprocesses."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from common.run_record import RunPaths
from services.learner import checkpoint
from services.replay.sampler import PrioritizedSampler
from tests.conftest import tensorboard_scalars, tfd

TINY = [
    "--preset", "smoke",
    "--set", "replay.min_size_transitions=40",
    "--set", "learner.batch_size=8",
    "--set", "exploration.epsilon_decay_steps=100",
]  # fmt: skip


def test_train_writes_the_run_record_and_resumes(tmp_path: Path) -> None:
    root = ["--set", f"run.root_dir={tmp_path}"]
    out = tfd("train", "--local", "--run", "t", "--steps", "100", *TINY, *root)
    assert out.returncode == 0, out.stderr
    run = tmp_path / "t"
    assert "num_robots = 1" in (run / "config.toml").read_text()
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    assert episodes, "100 random steps in the smoke arena end at least one episode"
    keys = {"episode", "robots", "score", "success", "collisions", "steps", "global_step", "time"}
    assert keys <= set(episodes[0]) and isinstance(episodes[0]["success"], bool)
    assert [e["episode"] for e in episodes] == list(range(1, len(episodes) + 1))
    curves = tensorboard_scalars(run)  # the same episodes in TensorBoard, against env steps
    assert [s for s, _ in curves["train/score"]] == [e["global_step"] for e in episodes]
    assert curves["train/successes_last_100"][-1][1] == sum(e["success"] for e in episodes)
    info = checkpoint.read_info(RunPaths(run).checkpoint)
    assert info.variant == "tfdueling" and info.counters["global_step"] == 100
    first_updates = info.counters["updates"]
    assert first_updates > 0  # 60 steps past the minimum at 0.5 updates per step

    assert len({e["incarnation"] for e in episodes}) == 1

    # a line written after the last checkpoint (as by a trainer killed after it) is kept on
    # resume, and numbering continues after it
    late = {**episodes[-1], "episode": len(episodes) + 1, "score": -12345}
    with (run / "episodes.jsonl").open("a") as f:
        f.write(json.dumps(late) + "\n")
    again = tfd("train", "--local", "--run", "t", "--steps", "50", *TINY, *root)
    assert again.returncode == 0, again.stderr
    assert "resumed" in again.stderr
    info = checkpoint.read_info(RunPaths(run).checkpoint)
    assert info.counters["global_step"] == 150 and info.counters["updates"] > first_updates
    assert checkpoint.read_info(RunPaths(run).checkpoint_prev).counters["global_step"] == 100
    more = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    assert more[: len(episodes) + 1] == [*episodes, late]  # nothing dropped or rewritten
    numbers = [e["episode"] for e in more]
    assert numbers == list(range(1, len(numbers) + 1))  # numbering continues, no repeats
    resumed = {e["incarnation"] for e in more[len(episodes) + 1 :]}
    assert len(resumed) <= 1 and resumed != {late["incarnation"]}

    ev = tfd("eval", "--checkpoint", str(RunPaths(run).checkpoint), "--episodes", "3", "--json")
    assert ev.returncode == 0, ev.stderr
    result = json.loads(ev.stdout)
    assert result["episodes"] == 3 and len(result["cumulative"]) == 3
    assert result["successes"] == result["cumulative"][-1]
    assert (result["variant"], result["robots"]) == ("tfdueling", 1)
    assert result["checkpoint"] == str(RunPaths(run).checkpoint)


def test_eval_of_a_bad_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_text("hello")
    out = tfd("eval", "--checkpoint", str(bad))
    assert out.returncode == 2
    assert (
        "bad.safetensors: not a readable checkpoint" in out.stderr and "Traceback" not in out.stderr
    )


def test_train_without_local_says_what_exists() -> None:
    out = tfd("train", "--steps", "1")
    assert out.returncode == 2 and "--local" in out.stderr


def test_prioritized_replay_in_the_local_trainer(tmp_path: Path) -> None:
    from common import config as cfgmod
    from services.local import Trainer

    overrides = [a for a in TINY[2:] if a != "--set"] + [
        "replay.sampler=prioritized",
        f"run.root_dir={tmp_path}",
        "learner.checkpoint_interval_s=1000",
    ]
    trainer = Trainer(cfgmod.load(preset="smoke", overrides=overrides), fresh=True, out=sys.stderr)
    trainer.run(max_env_steps=60)
    assert trainer.learner.updates > 0
    assert isinstance(trainer.sampler, PrioritizedSampler)
    # priorities were updated from TD errors: the leaves are no longer all the insert value
    leaves = trainer.sampler.tree.get(np.arange(trainer.store.size))
    assert len(set(np.round(leaves, 6).tolist())) > 1
