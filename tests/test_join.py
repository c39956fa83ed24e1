"""`tfd join` on loopback: two hosts' worth of actors join a run that is up, with ids they claim
(never one twice), the run's configuration fetched from its learner, and a restarted actor back
on its own id."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from bench.harness import free_port
from common import config as cfgmod
from services.up import status
from tests.test_fuzz import supervised_pids
from tests.test_up import wait_for

RUN = "join-test"


def test_joining_hosts_claim_distinct_ids_and_take_the_runs_configuration(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--set", "viewer.enabled=false", "--set", "replay.min_size_transitions=200"]
    up = ["up", "--preset", "smoke", "--actors", "0", "--run", RUN, "--connect", endpoint]
    up += [*common, "--set", f"run.root_dir={tmp_path / 'a'}", "--set", "learner.batch_size=8"]
    procs = {"a": subprocess.Popen([sys.executable, "-m", "services.cli", *up])}
    for host, actors in (("b", "2"), ("c", "1")):
        join = ["join", "--connect", endpoint, "--run", RUN, "--actors", actors]
        join += ["--set", f"run.root_dir={tmp_path / host}"]
        procs[host] = subprocess.Popen([sys.executable, "-m", "services.cli", *join])
    config = cfgmod.load(None, None, [f"run.name={RUN}", f"network.connect={endpoint}"])
    try:
        seen = wait_for(
            lambda: status(config),
            lambda s: len(s["actors"]) == 3 and all(a["chunks_sent"] > 0 for a in s["actors"]),
            240,
            "three joined actors did not deliver",
        )
        assert sorted(a["id"] for a in seen["actors"]) == [0, 1, 2]
        joined = tomllib.loads((tmp_path / "b" / RUN / "config.toml").read_text())
        assert joined["learner"]["batch_size"] == 8  # the run's, served by its learner
        assert joined["run"]["root_dir"] == str(tmp_path / "b")  # this host's own
        conf = tmp_path / "b" / RUN / "supervisord.conf"
        pids = supervised_pids(conf)
        slot0 = int((tmp_path / "b" / RUN / "actor-slot-0.id").read_text())
        os.kill(int(pids["actor-0"]), signal.SIGKILL)
        wait_for(
            lambda: supervised_pids(conf),
            lambda p: "actor-0" in p and p["actor-0"] != pids["actor-0"],
            120,
            "supervisord did not restart the killed actor",
        )
        again = wait_for(
            lambda: status(config),
            lambda s: (
                sorted(a["id"] for a in s["actors"]) == [0, 1, 2]
                and any(a["id"] == slot0 and a["env_steps"] > 0 for a in s["actors"])
            ),
            120,
            "the restarted actor did not come back",
        )
        assert len(again["actors"]) == 3  # on its own id again: no fourth id
    finally:
        for proc in procs.values():
            proc.send_signal(signal.SIGTERM)
        for proc in procs.values():
            try:
                proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                proc.kill()
        subprocess.run(["pkill", "-9", "-f", f"{RUN}/config.toml"], check=False)
        time.sleep(0.5)
