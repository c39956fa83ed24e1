"""Replay, actor and learner as real processes on loopback: training flows end to end."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from bench import harness
from bench.harness import free_port
from common.bus import session_config
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import ActorStatus, Keys, LearnerStatus, M, decode
from services.learner import checkpoint
from tests.conftest import tensorboard_scalars
from tests.test_actor_service import actor_args
from tests.test_replay_service import RUN, Service, wait_alive

FAST = [
    "--set", "learner.batch_size=8", "--set", "learner.batches_per_request=2",
    "--set", "learner.publish_every_updates=5", "--set", "replay.min_size_transitions=100",
]  # fmt: skip


def learner_args(port: int, root: Path) -> list[str]:
    return [
        sys.executable, "-m", "services.cli", "learner", "--preset", "smoke",
        "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
        "--set", f"network.connect=tcp/127.0.0.1:{port}", *FAST,
    ]  # fmt: skip


def status_of(s: zenoh.Session, key: str, expected: type[M]) -> M | None:
    for reply in s.get(key, timeout=2):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expected)
    return None


def wait_for(check: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.5)
    raise TimeoutError(what)


def stop_all(procs: list[subprocess.Popen[bytes]], replay: Service, *logs: Path) -> None:
    """SIGTERM every process still running (killed if it does not stop), then the replay if
    it was started; the logs are printed (pytest shows them when the test fails)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
    if replay.proc is not None:
        replay.stop()
    for path in (*logs, replay.log):
        if path.exists():
            print(path.read_text(errors="replace"))


def test_training_flows_and_a_restarted_learner_resumes(tmp_path: Path) -> None:
    port = free_port()
    replay = Service(tmp_path, port)
    replay.start(*FAST[2:4], *FAST[6:])
    logs = tmp_path / "learner.log"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        with open(logs, "ab") as log:
            learner = subprocess.Popen(learner_args(port, tmp_path), stdout=log, stderr=log)
            procs.append(learner)
            actor = subprocess.Popen(
                actor_args(port, tmp_path, 10**6, *FAST), stdout=log, stderr=log
            )
            procs.append(actor)
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        keys = Keys(RUN)
        with zenoh.open(conf) as s:
            wait_alive(s)

            def learned() -> bool:
                st = status_of(s, keys.status("learner"), LearnerStatus)
                return st is not None and st.weights_version >= 2

            wait_for(learned, 180, "the learner never published weights twice")
            first = status_of(s, keys.status("learner"), LearnerStatus)
            assert first is not None and first.updates >= 10

            def actor_caught_up() -> bool:
                a = status_of(s, keys.status("actor", 3), ActorStatus)
                return a is not None and a.weights_version >= 2

            wait_for(actor_caught_up, 60, "the actor never applied the learner's weights")
            lagged = wait_for_lag(s, keys)
            learner.send_signal(signal.SIGTERM)
            assert learner.wait(timeout=60) == 0
            saved = checkpoint.read_info(RunPaths(tmp_path / RUN).checkpoint).counters
            assert saved["weights_version"] >= lagged.weights_version  # the last one published
            with open(logs, "ab") as log:
                again = subprocess.Popen(learner_args(port, tmp_path), stdout=log, stderr=log)
            procs.append(again)

            def resumed() -> bool:
                st = status_of(s, keys.status("learner"), LearnerStatus)
                return st is not None and st.updates > first.updates

            wait_for(resumed, 120, "the restarted learner did not continue its update count")
            st = status_of(s, keys.status("learner"), LearnerStatus)
            assert st is not None and st.weights_version > saved["weights_version"]
        assert "resumed" in logs.read_text()
    finally:
        stop_all(procs, replay, logs)
    episodes = (tmp_path / RUN / "episodes.jsonl").read_text().splitlines()
    assert episodes, "the learner records the actors' finished episodes"
    rows = [
        json.loads(line) for line in (tmp_path / RUN / "learner.jsonl").read_text().splitlines()
    ]
    measured = [r for r in rows if "lag_versions_mean" in r]
    timed = [r for r in measured if "lag_s_mean" in r]  # a restarted learner may lack times
    assert measured and timed, "learner.jsonl reports the policy lag of the rows trained"
    for row in measured:
        assert all(math.isfinite(row[f"lag_versions_{stat}"]) for stat in STATS), row
        assert 0 <= row["lag_versions_p50"] <= row["weights_version"], row
    for row in timed:
        assert all(0 <= row[f"lag_s_{stat}"] < 600 for stat in STATS), row
    assert lagged.updates >= measured[0]["update"]  # the status shows a window of the file
    curves = tensorboard_scalars(tmp_path / RUN)  # both learners' lines, in TensorBoard too
    assert [s for s, _ in curves["learner/loss"]] == [r["update"] for r in rows if "loss" in r]
    assert "learner/mean_q" in curves and "learner/lag_versions_p95" in curves
    assert len(curves["train/score"]) == len(episodes)


STATS = ("mean", "p50", "p95")


def wait_for_lag(s: zenoh.Session, keys: Keys) -> LearnerStatus:
    """The learner's status once it reports the policy lag of rows acted by its weights."""

    def measured() -> LearnerStatus | None:
        st = status_of(s, keys.status("learner"), LearnerStatus)
        return st if st is not None and math.isfinite(st.lag_s_p95) else None

    wait_for(lambda: measured() is not None, 180, "the learner never measured the policy lag")
    st = measured()
    assert st is not None
    # one learner since the actor started: its rows lag by 0 or more of its own versions, and by
    # less time than the test has run
    assert 0 <= st.lag_versions_mean <= st.weights_version
    assert 0 <= st.lag_versions_p95 <= st.weights_version
    assert 0 <= st.lag_s_mean < 600 and 0 <= st.lag_s_p95 < 600
    return st


def test_a_learner_the_replay_never_answers_reopens_its_session_then_trains(
    tmp_path: Path,
) -> None:
    """No replay behind the router: sample requests go unanswered, and after 3 x
    network.timeout_s the learner reopens its session (logged), again and again, and still
    writes its checkpoint every learner.checkpoint_interval_s (longer than a session lasts);
    once a replay and an actor come, it trains through the new one."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        harness.tfd_argv("router", "--set", f"network.listen={endpoint}"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    logs = tmp_path / "learner.log"
    replay = Service(tmp_path, port)
    procs: list[subprocess.Popen[bytes]] = []
    try:
        with open(logs, "ab") as log:
            args = [*learner_args(port, tmp_path), "--set", "network.timeout_s=1",
                    "--set", "learner.checkpoint_interval_s=5"]  # fmt: skip
            procs.append(subprocess.Popen(args, stdout=log, stderr=log))
        wait_for(
            lambda: "through the open Zenoh session: reopening it" in logs.read_text(), 120,
            "the learner never reopened its session",
        )  # fmt: skip
        checkpoint_file = RunPaths(tmp_path / RUN).checkpoint
        wait_for(checkpoint_file.exists, 60, "no checkpoint while the sessions kept reopening")
        wait_for(
            lambda: logs.read_text().count("through the open Zenoh session: reopening it") >= 2, 60,
            "the learner reopened its session only once",
        )  # fmt: skip
        replay.start(
            *FAST[2:4], *FAST[6:], "--set", "network.mode=client", "--set",
            f"network.connect={endpoint}",
        )  # fmt: skip
        with open(logs, "ab") as log:
            actor = actor_args(port, tmp_path, 10**6, *FAST)
            procs.append(subprocess.Popen(actor, stdout=log, stderr=log))
        conf = session_config(NetworkConfig(mode="peer", connect=endpoint))
        with zenoh.open(conf) as s:
            keys = Keys(RUN)

            def trained() -> bool:
                st = status_of(s, keys.status("learner"), LearnerStatus)
                return st is not None and st.updates >= 5

            wait_for(trained, 180, "the learner did not train after its session was reopened")
            st = status_of(s, keys.status("learner"), LearnerStatus)
            assert st is not None and st.sessions_reopened >= 1  # its status says so
    finally:
        stop_all(procs, replay, logs)
        harness.stop(router)
