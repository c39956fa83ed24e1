"""A learner killed with SIGKILL and started again, among a real replay and actor on loopback:
its update count and weights version go on, the actor takes the new weights at once, and
``episodes.jsonl`` keeps every episode, numbered without a gap or a repeat."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import zenoh

from bench.harness import free_port
from common.bus import session_config
from common.config import NetworkConfig
from common.run_record import RunPaths, last_row
from common.wire import ActorStatus, Keys, LearnerStatus
from services.learner import checkpoint
from services.learner.versions import read_ceiling
from tests.test_actor_service import actor_args
from tests.test_learner_service import learner_args, status_of, stop_all, wait_for
from tests.test_replay_service import RUN, Service, wait_alive

KEYS = Keys(RUN)
EPISODE_STEPS = ["--set", "world.max_steps=25"]  # episodes end often, on both sides of the kill


def learner_status(s: zenoh.Session) -> LearnerStatus | None:
    return status_of(s, KEYS.status("learner"), LearnerStatus)


def actor_version(s: zenoh.Session) -> int:
    st = status_of(s, KEYS.status("actor", 3), ActorStatus)
    return st.weights_version if st is not None else -1


def episodes(paths: RunPaths) -> list[dict[str, int]]:
    return [json.loads(line) for line in paths.episodes.read_text().splitlines()]


def test_a_killed_learner_resumes_above_its_versions_and_keeps_every_episode(
    tmp_path: Path,
) -> None:
    port, paths = free_port(), RunPaths(tmp_path / RUN)
    replay = Service(tmp_path, port)
    replay.start()
    logs = tmp_path / "services.log"
    learner = [*learner_args(port, tmp_path), "--set", "learner.checkpoint_interval_s=1"]
    procs: list[subprocess.Popen[bytes]] = []
    try:
        with open(logs, "ab") as log:
            procs.append(subprocess.Popen(learner, stdout=log, stderr=log))
            actor = actor_args(port, tmp_path, 10**6, *EPISODE_STEPS)
            procs.append(subprocess.Popen(actor, stdout=log, stderr=log))
        conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        with zenoh.open(conf) as s:
            wait_alive(s)
            wait_for(lambda: actor_version(s) >= 2, 120, "the actor never took weights twice")
            wait_for(lambda: paths.checkpoint.exists() and bool(episodes(paths)), 60, "no record")
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait(timeout=10)
            saved = checkpoint.read_info(paths.checkpoint).counters  # the last before the kill
            logged = last_row(paths.learner, "update")
            assert logged is not None
            held = actor_version(s)
            before = episodes(paths)
            ceiling = read_ceiling(paths.weights_version)  # made durable before publishing
            with open(logs, "ab") as log:
                procs.append(subprocess.Popen(learner, stdout=log, stderr=log))
            wait_for(lambda: learner_status(s) is not None, 90, "the learner did not come back")
            seen, first = time.monotonic(), learner_status(s)
            assert first is not None and first.updates >= saved["updates"]
            assert ceiling is not None and ceiling >= max(held, logged["weights_version"])
            # its first version, as its start row says (its status may be a publication on)
            rows = [json.loads(line) for line in paths.learner.read_text().splitlines()]
            start = next(r for r in rows if r["incarnation"] != logged["incarnation"])
            assert start["weights_version"] == ceiling + 1 > saved["weights_version"]
            assert first.weights_version >= start["weights_version"]
            while actor_version(s) < first.weights_version and time.monotonic() - seen < 10:
                time.sleep(0.05)
            applied_s = time.monotonic() - seen
            print(f"the actor took v{first.weights_version} (it held v{held}) in {applied_s:.2f} s")
            assert applied_s < 2.5
            after = len(before)
            wait_for(lambda: len(episodes(paths)) > after, 60, "no episode after the restart")
    finally:
        stop_all(procs, replay, logs)
    rows = episodes(paths)
    assert rows[: len(before)] == before  # nothing rewritten or dropped
    assert [r["episode"] for r in rows] == list(range(1, len(rows) + 1))  # no gap, no repeat
    writers = [r["incarnation"] for r in rows]
    assert len(set(writers)) == 2  # the killed learner's lines, then the new one's:
    assert writers == sorted(writers, key=writers.index)
    assert "resumed" in logs.read_text()
