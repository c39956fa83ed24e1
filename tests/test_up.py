"""`tfd up`: the whole stack under a real supervisord, for a bounded time."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import zenoh

from bench.harness import free_port
from common import config as cfgmod
from common.bus import session_config
from common.wire import Keys, LearnerStatus, encode
from services.up import figures, format_status, status
from tests.conftest import actor_status

RUN = "up-test"


def wait_for(read: Any, check: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = read()
        if check(value):
            return value
        time.sleep(1)
    raise TimeoutError(f"{what}: last seen {value}")


# quick training on the smoke preset: learning starts after 200 transitions, small batches
QUICK = (
    "replay.min_size_transitions=200", "learner.publish_every_updates=5", "learner.batch_size=8",
    "learner.batches_per_request=2", "actor.chunk_steps=16",
)  # fmt: skip


def start_stack(
    root: Path, run: str, actors: int, *extra: str
) -> tuple[subprocess.Popen[bytes], cfgmod.Config, Path]:
    """``tfd up --preset smoke`` of run ``run`` under ``root`` on a free router port with the
    :data:`QUICK` settings and ``extra`` overrides; its process, the configuration a client of
    it uses (``tfd status``), and its log."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    overrides = [f"run.root_dir={root}", *QUICK, *extra]
    args = ["up", "--preset", "smoke", "--actors", str(actors), "--run", run]
    args += ["--connect", endpoint]
    for item in overrides:
        args += ["--set", item]
    log = root / "up.log"
    with open(log, "wb") as out:
        argv = [sys.executable, "-m", "services.cli", *args]
        proc = subprocess.Popen(argv, stdout=out, stderr=out)
    config = cfgmod.load(
        "smoke", None, [*overrides, f"run.name={run}", f"network.connect={endpoint}"]
    )
    return proc, config, log


def test_the_learner_line_of_tfd_status_shows_the_policy_lag() -> None:
    def learner_line(msg: LearnerStatus) -> str:
        s = {"run": "r", "alive": ["learner/0"], "learner": figures(msg), "actors": []}
        return format_status(s).splitlines()[1]

    measured = LearnerStatus(120, 4, 2.0, 3, 0.5, 1.0, 1.5, 3.0, 8.25, 12.5)
    assert learner_line(measured) == (
        "learner: updates 120, weights v4, policy lag p95 3.0 versions, 12.5 s"
    )
    untimed = LearnerStatus(120, 4, 2.0, 3, 0.5, 1.0, 1.5, 3.0)  # versions it never published
    assert learner_line(untimed).endswith("policy lag p95 3.0 versions")
    fresh = LearnerStatus(0, 0, 0.0, 0, 0.0, 0.0)
    assert learner_line(fresh) == "learner: updates 0, weights v0, policy lag not measured yet"
    reopened = dataclasses.replace(fresh, sessions_reopened=1)
    assert learner_line(reopened).endswith("not measured yet; session reopened 1 time")


def test_the_actor_line_of_tfd_status_shows_duplicates_refusals_and_stale_chunks() -> None:
    msg = dataclasses.replace(actor_status(3, 100, 2, 5, 40.0), duplicates=4, refused=1, stale=2)
    line = format_status({"run": "r", "alive": [], "actors": [figures(msg)]}).splitlines()[1]
    assert line.startswith("actor 3: 100 env steps (40.0/s)")
    assert line.endswith("replay answered 4 duplicates, refused 1 and 2 stale")
    msg = dataclasses.replace(msg, sessions_reopened=3)
    line = format_status({"run": "r", "alive": [], "actors": [figures(msg)]}).splitlines()[1]
    assert line.endswith("refused 1 and 2 stale; session reopened 3 times")


def test_tfd_status_names_alive_services_that_sent_no_status_and_unreadable_replies(
    tmp_path: Path,
) -> None:
    """Peers on a real router: actor 7 holds a token but no status queryable, actor 8 answers
    garbage, actor 9 a valid status: 9 is listed, 7 silent, 8 unreadable, and the text says so."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--set", f"network.listen={endpoint}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    config = cfgmod.load("smoke", None, [f"run.name={RUN}", f"network.connect={endpoint}"])
    keys = Keys(RUN)
    try:
        with zenoh.open(session_config(config.network)) as peer:
            tokens = [peer.liveliness().declare_token(keys.alive("actor", i)) for i in (7, 8, 9)]
            garbage = peer.declare_queryable(
                keys.status("actor", 8), lambda q: q.reply(keys.status("actor", 8), b"\x93junk")
            )
            valid = peer.declare_queryable(
                keys.status("actor", 9),
                lambda q: q.reply(keys.status("actor", 9), encode(actor_status(9, 5, 0, 1, 2.0))),
            )
            seen = wait_for(
                lambda: status(config, timeout_s=2.0), lambda s: len(s["alive"]) == 3, 30,
                "the peer's tokens never reached tfd status",
            )  # fmt: skip
            del tokens, garbage, valid
    finally:
        router.terminate()
        router.wait(timeout=30)
    assert [a["id"] for a in seen["actors"]] == [9]
    assert seen["silent"] == ["actor/7"]
    assert len(seen["unreadable"]) == 1 and seen["unreadable"][0].startswith(
        f"{keys.prefix}/status/actor/8: "
    ), seen["unreadable"]
    text = format_status(seen)
    assert "alive but sent no status in time: actor/7\n" in text
    assert f"unreadable status reply {keys.prefix}/status/actor/8: " in text


def test_the_whole_stack_trains_restarts_a_killed_actor_and_stops_cleanly(tmp_path: Path) -> None:
    ports = (f"viewer.web_port={free_port()}", f"viewer.grpc_port={free_port()}")
    proc, config, log = start_stack(tmp_path, RUN, 2, *ports)
    try:
        first = wait_for(
            lambda: status(config),
            lambda s: (
                s.get("replay", {}).get("size", 0) > 0
                and s.get("learner", {}).get("updates", 0) > 0
                and len(s["actors"]) == 2
                and all(a["weights_version"] >= 1 for a in s["actors"])
                and set(s["alive"]) == {"replay/0", "learner/0", "actor/0", "actor/1", "viewer/0"}
            ),
            240,
            "the stack did not train with all its services alive on learned weights",
        )
        pids = subprocess.run(
            ["pgrep", "-f", f"services.cli actor --id 0 .*{RUN}"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.split()
        assert pids, "actor 0 not found"
        os.kill(int(pids[0]), signal.SIGKILL)
        steps_before = next(a["env_steps"] for a in first["actors"] if a["id"] == 0)
        wait_for(
            lambda: status(config),
            lambda s: any(a["id"] == 0 and a["env_steps"] < steps_before for a in s["actors"]),
            120,
            "supervisord did not restart the killed actor",
        )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=90) == 0
        said = log.read_text()
        web, grpc = config.viewer.web_port, config.viewer.grpc_port
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
        assert f"live view at {url}" in said
    finally:
        if proc.poll() is None:
            proc.kill()
        subprocess.run(["pkill", "-9", "-f", f"{RUN}/config.toml"], check=False)
        print(log.read_text(errors="replace"))
    run_dir = tmp_path / RUN
    assert (run_dir / "replay.snap").exists() and (run_dir / "checkpoint.safetensors").exists()
    assert "stopped: snapshot of" in (run_dir / "logs" / "replay.log").read_text()


def test_tfd_status_without_a_router_says_so() -> None:
    from tests.conftest import tfd

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tfd("status", "--connect", endpoint, "--set", "network.timeout_s=1", timeout=60)
    assert out.returncode == 1
    assert f"cannot reach the run's router at {endpoint}" in out.stderr
    assert "Traceback" not in out.stderr
