"""What ``tfd ray`` asks of Ray per service (pure, no Ray), the refusals before anything
starts, the order of ``tfd ray down``, and the launcher that ties a service to its Ray worker
(real processes: a service outlives no killed worker)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.netns import alive
from common import config as cfgmod
from common.config import ConfigError
from services.cli import build_parser
from services.ray import placement

ENDPOINT = "tls/10.0.0.1:7447"


def load(*overrides: str, auth: Path | None = None) -> cfgmod.Config:
    base = ["run.name=r1", "run.root_dir=/srv/runs"]
    if auth is not None:
        base.append(f"network.auth_dir={auth}")
    return cfgmod.load("smoke", None, [*base, *overrides])


def test_the_plan_places_each_service_by_its_resources(tmp_path: Path) -> None:
    config = load("ray.actor_cpus=2", "ray.learner_cpus=1.5", auth=tmp_path)
    specs = {s.service: s for s in placement.plan(config, 2, ENDPOINT)}
    assert list(specs) == ["router", "replay", "learner", "viewer", "actor-0", "actor-1"]
    folder = {"tfd_run_folder": placement.RESOURCE_SHARE}
    for name in ("router", "replay", "learner", "viewer"):
        assert specs[name].resources == folder, name
    assert specs["router"].args == ("router", "--set", "network.listen=tls/{node_ip}:7447")
    assert specs["learner"].num_cpus == 1.5 and specs["learner"].num_gpus == 0
    assert specs["actor-1"].args == (
        "actor", "--id", "auto", "--slot", "1", "--set", f"network.connect={ENDPOINT}",
    )  # fmt: skip
    assert specs["actor-0"].num_cpus == 2 and specs["actor-0"].spread
    assert specs["actor-0"].actor_name("r1") == "tfd/r1/actor-0"
    for spec in specs.values():  # every tfd command line parses
        build_parser().parse_args([*spec.args, "--config", "/srv/runs/r1/config.toml"])


def test_a_cuda_learner_asks_for_a_gpu_and_may_leave_the_run_folder(tmp_path: Path) -> None:
    config = load("learner.device=cuda", "ray.learner_with_run_folder=false",
                  "viewer.enabled=false", auth=tmp_path)  # fmt: skip
    learner = {s.service: s for s in placement.plan(config, 0, ENDPOINT)}["learner"]
    assert learner.num_gpus == 1 and learner.resources == {}


def test_the_router_is_reached_at_router_host_where_one_is_named(tmp_path: Path) -> None:
    named = load("ray.router_host=tfd-router.tfd.svc.cluster.local", auth=tmp_path)
    assert placement.connect_endpoint(named, "10.1.2.3") == (
        "tls/tfd-router.tfd.svc.cluster.local:7447"
    )
    assert placement.connect_endpoint(load(auth=tmp_path), "10.1.2.3") == "tls/10.1.2.3:7447"
    assert placement.connect_endpoint(load("network.insecure=true"), "10.1.2.3") == (
        "tcp/10.1.2.3:7447"
    )


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (("run.root_dir=runs",), "run.root_dir"),  # relative: each node its own
        ((), "network.auth_dir"),  # beyond loopback without TLS and passwords
    ],
)
def test_what_cannot_work_across_nodes_is_refused_naming_the_key(
    overrides: tuple[str, ...], key: str
) -> None:
    with pytest.raises(ConfigError) as caught:
        placement.check(load(*overrides))
    assert caught.value.key == key and key in str(caught.value)


def test_ray_settings_are_checked_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"ray\.actor_cpus must be >= 0"):
        load("ray.actor_cpus=-1")
    with pytest.raises(ConfigError, match=r"ray\.run_folder_resource"):
        load("ray.run_folder_resource=a b")


def test_down_stops_actors_first_and_the_router_last() -> None:
    names = ["router", "actor-1", "learner", "replay", "viewer", "actor-0"]
    assert placement.stop_stages(names) == [
        ["actor-0", "actor-1"], ["viewer"], ["learner", "replay"], ["router"],
    ]  # fmt: skip
    assert placement.actor_slot("actor-12") == 12 and placement.actor_slot("replay") is None


def test_the_ray_commands_parse() -> None:
    parser = build_parser()
    up = parser.parse_args(["ray", "up", "--run", "x", "--actors", "3", "--wait"])
    assert (up.address, up.actors, up.wait) == ("auto", 3, True)
    down = parser.parse_args(["ray", "down", "--run", "x", "--address", "h:6379"])
    assert down.address == "h:6379" and down.handler.__name__ == "run_down"
    with pytest.raises(SystemExit):
        parser.parse_args(["ray", "scale", "--run", "x"])  # --actors is required


def test_a_launched_service_dies_with_the_process_that_started_it(tmp_path: Path) -> None:
    """The parent (a stand-in for the Ray worker: a real process) is SIGKILLed; the kernel
    then kills the service the launcher exec'd into."""
    pid_file = tmp_path / "child.pid"
    service = (
        f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(600)"
    )
    worker = tmp_path / "worker.py"
    worker.write_text(
        "import os, subprocess, sys, time\n"
        "subprocess.Popen([sys.executable, '-m', 'services.ray.launch', str(os.getpid()), '--',\n"
        f"                  sys.executable, '-c', {service!r}])\n"
        "time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, str(worker)])
    try:
        deadline = time.monotonic() + 60
        while not (pid_file.exists() and pid_file.read_text()):
            assert time.monotonic() < deadline and parent.poll() is None, "no child started"
            time.sleep(0.05)
        child = int(pid_file.read_text())
        assert alive(child)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while alive(child):
            assert time.monotonic() < deadline, "the child outlived its parent"
            time.sleep(0.05)
    finally:
        parent.kill()
        parent.wait(timeout=30)


def test_a_launched_service_starts_with_no_signal_blocked(tmp_path: Path) -> None:
    """A Ray worker's main thread blocks SIGINT; what the launcher execs does not inherit it."""
    worker = tmp_path / "worker.py"
    worker.write_text(
        "import os, signal, subprocess, sys\n"
        "signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT, signal.SIGUSR1])\n"
        "show = [sys.executable, '-c', 'print(open(\"/proc/self/status\").read())']\n"
        "launch = [sys.executable, '-m', 'services.ray.launch', str(os.getpid()), '--']\n"
        "for argv in (show, launch + show):\n"
        "    out = subprocess.run(argv, capture_output=True, text=True).stdout\n"
        "    print(out.split('SigBlk:')[1].split()[0])\n"
    )
    done = subprocess.run(
        [sys.executable, str(worker)], capture_output=True, text=True, timeout=60, check=True
    )
    plain, launched = (int(mask, 16) for mask in done.stdout.split())
    assert plain == (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGUSR1 - 1))  # inherited
    assert launched == 0


def test_the_launcher_refuses_a_parent_already_gone() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "services.ray.launch", "1", "--", sys.executable, "-c", "print(1)"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 1 and done.stdout == ""
