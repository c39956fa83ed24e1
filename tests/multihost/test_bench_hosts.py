"""``tfd bench e2e --hosts``: the run across namespace hosts against one host, in one invocation
(tiny: one actor per host, a few steps and updates); the figures' shape, not their values."""

from __future__ import annotations

import json
import math
import os
import subprocess

import pytest

from bench.harness import tfd_argv
from bench.netns import unavailable
from tests.conftest import tfd

pytestmark = pytest.mark.timeout(600)


# split CPUs: 2 hosts and 2 timed publications, which is enough to see where each process ran
@pytest.mark.parametrize(
    ("split", "hosts", "trials"), [(False, 3, 5), (True, 2, 2)], ids=["shared-cpus", "split-cpus"]
)
def test_hosts_bench_reports_both_layouts_and_their_ratios(
    split: bool, hosts: int, trials: int
) -> None:
    reason = unavailable()
    if reason is not None:
        pytest.skip(f"multihost: {reason}")
    cpus = sorted(os.sched_getaffinity(0))
    if split and len(cpus) < 2:
        pytest.skip(f"--split-cpus needs 2 or more CPUs, this test has {cpus}")
    out = tfd(
        "bench", "e2e", "--preset", "smoke", "--hosts", str(hosts), "--actors-per-host", "1",
        "--steps", "40", "--updates", "3", "--weights-trials", str(trials), "--json",
        *(["--split-cpus"] if split else []),
        timeout=540,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    data = json.loads(out.stdout)
    assert data["hosts"] == hosts and data["actors_per_host"] == 1
    ids = [f"actor-{100 + k}" for k in range(hosts - 1)]
    half = len(cpus) // 2
    services, actors = (cpus[:half], cpus[half:]) if split else (cpus, cpus)
    assert data["split_cpus"] == ({"services": services, "actors": actors} if split else None)
    for layout in ("one_host", "hosts_run"):
        figures = data[layout]
        # each process of the weights phase, read back while it ran: router, replay, actors
        seen = figures["cpus"]
        assert sorted(seen) == [*ids, "replay", "router"], seen
        for name, on in seen.items():
            assert on == (actors if name.startswith("actor") else services), (name, on)
        assert figures["actors"] == hosts - 1 and len(figures["actor_steps_per_s"]) == hosts - 1
        assert all(x > 0 for x in figures["actor_steps_per_s"])
        assert figures["learner_fed_updates_per_s"] > 0 and figures["learner_ratio"] > 0
        assert len(figures["weights_ms"]) == trials and max(figures["weights_ms"]) < 30_000
        assert 0 < figures["weights_first_ms"] < 30_000  # reported apart, not dropped
        arrived = figures["weights_arrived_ms"]
        assert len(arrived) == trials and all(
            0 < a <= w for a, w in zip(arrived, figures["weights_ms"], strict=True)
        )
    assert data["hosts_run"]["layout"] == f"{hosts} hosts"
    assert data["one_host"]["layout"] == "one host"
    assert all(math.isfinite(v) and v > 0 for v in data["ratios"].values())
    assert max(data["weights_bytes"].values()) > 1_000_000  # the full-size network


def test_hosts_bench_refuses_fewer_than_two_hosts() -> None:
    out = tfd("bench", "e2e", "--hosts", "1", timeout=60)
    assert out.returncode == 2 and "--hosts needs N >= 2" in out.stderr


def test_split_cpus_is_refused_without_hosts_or_on_one_cpu() -> None:
    out = tfd("bench", "e2e", "--split-cpus", timeout=60)
    assert out.returncode == 2 and "--split-cpus is only for --hosts" in out.stderr
    one = min(os.sched_getaffinity(0))
    out = subprocess.run(
        ["taskset", "-c", str(one), *tfd_argv("bench", "e2e", "--hosts", "2", "--split-cpus")],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    assert f"--split-cpus needs 2 or more CPUs, this process has [{one}]" in out.stderr
