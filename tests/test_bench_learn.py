"""`tfd bench learn` and the fresh-experience phase of `tfd bench e2e`: curves, reports and
arguments on hand-made records, and the local trainer's env-step budget on a real (tiny) run."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import pytest

from bench import e2e_lag, learn_bench
from bench.learn_curves import TrainingCurve, plot_curves
from bench.learn_target import meets
from services.evaluate import EvalResult
from tests.conftest import tfd


def write_episodes(path: Path, successes: list[bool], steps_each: int = 10) -> Path:
    """An ``episodes.jsonl`` whose episode ``k`` (from 0) ends at global step ``10 (k + 1)``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for k, ok in enumerate(successes):
            row = {"episode": k + 1, "success": ok, "global_step": steps_each * (k + 1),
                   "time": 0.5 * (k + 1), "score": 1.0}  # fmt: skip
            f.write(json.dumps(row) + "\n")
    return path


def result(successes: int, episodes: int = 100) -> EvalResult:
    r = EvalResult()
    r.episodes, r.successes = episodes, successes
    return r


def test_curve_counts_successes_in_the_last_100_against_env_steps(tmp_path: Path) -> None:
    path = write_episodes(tmp_path / "episodes.jsonl", [k % 2 == 0 for k in range(150)])
    with path.open("a") as f:
        f.write('{"episode": 151, "success": tr')  # a crash mid-write adds nothing
    curve = TrainingCurve.read(path)
    assert curve.episodes == 150
    assert curve.global_step[:3] == [10, 20, 30] and curve.time_s[-1] == 75.0
    assert curve.successes[:4] == [1, 1, 2, 2]  # episodes 0 and 2 succeeded
    assert curve.successes[99] == 50 and curve.successes[149] == 50  # the window is 100 long
    points = curve.points(30)
    assert len(points) == 30 and points[-1] == (75.0, 1500, 50)
    assert points[0] == (2.5, 50, 3)  # every 5th episode: the 5th has 3 successes so far
    assert TrainingCurve.read(tmp_path / "missing.jsonl").points() == []


def test_curves_are_overlaid_in_one_png(tmp_path: Path) -> None:
    local = TrainingCurve.read(write_episodes(tmp_path / "a.jsonl", [True] * 40))
    services = TrainingCurve.read(write_episodes(tmp_path / "b.jsonl", [False, True] * 30, 7))
    out = plot_curves({"local": local, "services": services}, tmp_path / "x" / "c.png", "t")
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (500, 900, 3)


def trained(greedy: int, figures: dict[str, float] | None = None) -> learn_bench.TrainedRun:
    curve = TrainingCurve([1.0, 2.0], [100, 200], [0, 1])
    return learn_bench.TrainedRun(40.0, 200, 100, result(greedy), curve, figures or {})


def test_side_by_side_report_and_targets() -> None:
    nan = math.nan
    figures = {
        "lag_versions_mean": 1.0, "lag_versions_p95": 2.0, "lag_s_mean": nan, "lag_s_p95": nan,
        "actor_resends": 0, "actor_duplicates": 0, "actor_dropped": 0, "replay_duplicates": 1,
    }  # fmt: skip
    runs = {"local": trained(30), "services": trained(18, figures)}
    bench = learn_bench.LearnBench(200, None, result(5), runs, "curves.png")
    assert bench.services_vs_local() == pytest.approx(0.6)
    assert runs["local"].meets(result(5)) and not runs["services"].meets(result(7))
    text = learn_bench.format_report(bench)
    assert "budget of each training run: 200 env steps, no time cap" in text
    assert "100 updates in 40.0 s (2.50 updates/s on this host)" in text
    assert "greedy 30 successes (30 %), ratio to random 6.00" in text
    assert "policy lag at the learner: p95 2.0 versions, n/a s" in text
    assert "replay duplicates 1" in text
    assert "services / local greedy successes: 0.60 (target >= 0.67, within 1.5x: missed)" in text
    data = json.loads(json.dumps(bench.as_dict()))
    assert data["runs"]["services"]["ratio"] == pytest.approx(18 / 5)
    assert data["runs"]["local"]["meets_target"] and data["curves_png"] == "curves.png"
    assert data["runs"]["services"]["replay_duplicates"] == 1
    local_only = learn_bench.LearnBench(None, 1500.0, result(0), {"local": trained(0)})
    assert local_only.services_vs_local() is None
    assert "no env-step limit, at most 1500 s" in learn_bench.format_report(local_only)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    learn_bench.add_arguments(parser)
    return parser.parse_args(argv)


def test_budget_and_flags_from_the_arguments(tmp_path: Path) -> None:
    assert learn_bench.budget_of(parse()) == learn_bench.Budget(20_000, None)
    assert learn_bench.budget_of(parse("--seconds", "60")) == learn_bench.Budget(None, 60.0)
    assert learn_bench.budget_of(parse("--steps", "300")) == learn_bench.Budget(300, None)
    both = learn_bench.budget_of(parse("--steps", "300", "--seconds", "9"))
    assert both == learn_bench.Budget(300, 9.0)
    flags = learn_bench.config_flags(parse("--set", "learner.batch_size=4"))
    assert flags == ["--preset", "smoke", "--set", "learner.batch_size=4"]
    assert learn_bench.config_flags(parse("--preset", "paper-2-tfdqn"))[:2] == [
        "--preset", "paper-2-tfdqn",
    ]  # fmt: skip
    assert learn_bench.run(parse("--services", "--seconds", "9")) == 2  # it needs steps
    assert learn_bench.run(parse("--steps", "5", "--no-local")) == 2


def test_lag_figures_their_targets_and_the_worst_window(tmp_path: Path) -> None:
    log = tmp_path / "learner.jsonl"
    rows = [{"update": 100, "loss": 1.0}, {"update": 200, "lag_versions_p95": 2.0},
            {"update": 300, "lag_versions_p95": 1.0, "lag_s_p95": 4.5}]  # fmt: skip
    log.write_text("".join(json.dumps(r) + "\n" for r in rows) + "{not json\n")
    assert e2e_lag.worst_windows(log) == (2.0, 4.5)
    assert all(math.isnan(x) for x in e2e_lag.worst_windows(tmp_path / "none.jsonl"))
    actor = {f: 0.0 for f in e2e_lag.ACTOR_FIELDS} | {"steps_per_s": 41.5, "throttled_s": 3.0}
    run = e2e_lag.LagRun(
        60.0, 500, 5, 30.0, 80.0, 200.0, 600.0, 90.0, 700.0, 1.0, 2.0, 2.5, 4.5, 0, 12.0,
        {"0": actor},
    )  # fmt: skip
    assert run.meets() and run.as_dict()["meets_target"]  # trained rows' age has no target
    text = "\n".join(e2e_lag.format_lines({"1": run}))
    assert "arriving experience lag p95 2.0 versions and 4.5 s" in text
    assert "trained rows' age p95 80.0 versions and 600.0 s" in text
    assert "actor 0: 41.5 env steps/s, 0 resends, 0 duplicates, 0 dropped, throttled 3.0 s" in text
    assert "zero resends and duplicates: met" in text
    assert not replace(run, actors={"0": actor | {"resends": 1.0}}).meets()
    assert not replace(run, insert_lag_s_p95=11.0).meets()
    unmeasured = replace(run, insert_lag_versions_p95=math.nan, insert_lag_s_p95=math.nan)
    assert not unmeasured.meets() and unmeasured.as_dict()["insert_lag_s_p95"] is None
    assert "p95 n/a versions" in e2e_lag.format_lines({"1": unmeasured})[0]


def test_local_trainer_and_services_train_for_the_same_env_steps(tmp_path: Path) -> None:
    tiny = ["replay.min_size_transitions=50", "learner.batch_size=4", "world.max_steps=20",
            "learner.batches_per_request=2", f"run.root_dir={tmp_path}"]  # fmt: skip
    out = tfd(
        "bench", "learn", "--services", "--steps", "60", "--episodes", "1", "--json",
        *(flag for item in tiny for flag in ("--set", item)), timeout=280,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["steps"] == 60 and data["seconds"] is None and data["random"]["episodes"] == 1
    local, services = data["runs"]["local"], data["runs"]["services"]
    assert local["env_steps"] == 60 and local["updates"] == 11  # 1 per step from 50 stored on
    assert local["episodes"] >= 2 and services["env_steps"] >= 60
    assert services["actor_resends"] >= 0 and services["replay_duplicates"] >= 0
    assert "lag_s_p95" in services and services["greedy"]["episodes"] == 1
    assert data["curves_png"] == str(tmp_path / "bench-learn" / "curves.png")
    assert cv2.imread(data["curves_png"]) is not None
    assert (tmp_path / "bench-learn-services" / "checkpoint.safetensors").exists()


def test_fresh_experience_phase_reports_every_service() -> None:
    fast = ["--preset", "smoke"]
    for item in ("learner.batch_size=4", "learner.batches_per_request=2",
                 "learner.publish_every_updates=2"):  # fmt: skip
        fast += ["--set", item]
    runs = e2e_lag.measure(fast, 5.0, counts=(1,))
    run = runs["1"]
    assert run.seconds >= 5.0 and run.weights_version >= 0 and run.replay_duplicates >= 0
    assert set(run.actors) == {"0"} and run.actors["0"]["env_steps"] > 0
    assert set(run.actors["0"]) == set(e2e_lag.ACTOR_FIELDS)


def test_ablation_arms_are_picked_by_name_and_the_best_wins_on_iqm() -> None:
    from bench import learn_ablation as ab
    from bench.learn_arms import ARMS, EARLIER, Arm

    assert ab.pick_arms(None) == ARMS
    picked = ab.pick_arms("shift, smoke-n3,uniform-n1")
    assert [a.name for a in picked] == ["shift", "smoke-n3", "uniform-n1"]  # as given
    assert picked[2] in EARLIER
    with pytest.raises(ValueError, match="unknown nope"):
        ab.pick_arms("smoke-n3,nope")
    curve = TrainingCurve([], [], [])

    def ran(arm: Arm, seed: int, successes: int, updates: int) -> ab.ArmRun:
        return ab.ArmRun(arm, seed, {"greedy": {"successes": successes, "episodes": 100},
                                     "updates": updates}, curve)  # fmt: skip

    a, b, c = ARMS[:3]
    state = next(x for x in ARMS if x.state)
    runs = [ran(a, 0, 10, 50), ran(a, 1, 9, 50), ran(a, 2, 12, 50), ran(b, 0, 30, 90),
            ran(b, 1, 31, 90), ran(c, 0, 31, 60), ran(c, 1, 30, 60),
            ran(state, 0, 99, 5)]  # fmt: skip
    assert ab.best(runs) == c  # IQM 30.5 for b and c: fewer updates wins; the floor never does
    more = [ran(a, k, 60, 50) for k in (3, 4, 5)]
    assert ab.best([*runs, *more]) == a  # 9 10 12 60 60 60: IQM 35.5 > 30.5
    assert ab.best([*runs, *more], seeds=2) == c  # on the seeds all ran, the extra ones aside
    assert meets(30, 100, 10) and not meets(29, 100, 10) and not meets(19, 100, 1)
    every = {a.name for a in (*ARMS, *EARLIER)}
    assert len(every) == len(ARMS) + len(EARLIER)  # names are unique


def test_ablation_runs_each_arm_for_the_same_steps_and_reruns_the_baseline_and_the_best(
    tmp_path: Path,
) -> None:
    tiny = ["replay.min_size_transitions=50", "learner.batch_size=4", "world.max_steps=20",
            f"run.root_dir={tmp_path}"]  # fmt: skip
    command = [
        "bench", "learn", "--ablation", "--arms", "smoke-n3,shift-tau,state-mlp", "--steps",
        "60", "--episodes", "1", "--seeds", "2", "--seeds-rest", "1", "--jobs", "2", "--json",
        "--save", str(tmp_path / "saved"), *(flag for item in tiny for flag in ("--set", item)),
    ]  # fmt: skip
    out = tfd(*command, timeout=400)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    runs = data["runs"]
    first = [(r["arm"], r["seed"]) for r in runs[:3]]
    assert first == [("smoke-n3", 0), ("shift-tau", 0), ("state-mlp", 0)]
    assert data["baseline"] == "smoke-n3" and data["best"] in ("smoke-n3", "shift-tau")
    again = {r["arm"] for r in runs[3:]}
    assert {r["seed"] for r in runs[3:]} == {1} and again == {"smoke-n3", data["best"]}
    pixel = [r for r in runs if not r["state"]]
    assert all(r["env_steps"] == 60 and r["updates"] == 11 for r in pixel)  # 1 per step from 50
    assert all(r["updates_per_transition"] == r["updates_per_env_step"] for r in runs)  # 1 robot
    assert "learner.target_tau=0.005" in runs[1]["sets"]
    arms = data["arms"]
    assert arms["smoke-n3"]["seeds"] == 2 and arms["state-mlp"]["seeds"] == 1
    assert set(arms["smoke-n3"]) >= {"greedy_iqm", "greedy_ci95", "steps_to_20", "steps_to_80_iqm"}
    meta = data["meta"]
    assert meta["commit"] and meta["host"] and meta["date"] and "cpu_flags" in meta
    root = tmp_path / "bench-learn-ablation"
    config = (root / "shift-tau-s0" / "config.toml").read_text()  # the child's own record
    assert 'augment = "shift"' in config and "target_tau = 0.005" in config
    assert (root / "state-mlp-s0" / "episodes.jsonl").read_text()  # the floor's record
    saved = tmp_path / "saved"
    assert json.loads((saved / "ablation.json").read_text())["best"] == data["best"]
    assert (saved / "table.md").read_text().startswith("| arm |")
    assert cv2.imread(str(saved / "curves.png")) is not None
    kept = tfd(*command, "--reuse", timeout=120)  # every figure kept: nothing trains again
    assert kept.returncode == 0 and "started" not in kept.stderr, kept.stderr
    assert json.loads(kept.stdout)["runs"] == runs
    bad = tfd("bench", "learn", "--ablation", "--arms", "nope", timeout=60)
    assert bad.returncode == 2 and "unknown nope" in bad.stderr
    bad = tfd("bench", "learn", "--ablation", "--seeds", "2", "--seeds-rest", "3", timeout=60)
    assert bad.returncode == 2 and "--seeds-rest must be between 1 and --seeds" in bad.stderr
