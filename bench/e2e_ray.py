"""``tfd bench e2e --engine ray``: the whole run under Ray against the same run under ``tfd up``.

Each round starts the same run (router, replay, learner, one actor; TLS and passwords on, the
rate limiter off so neither side waits for the other) twice on this machine, one after the
other: under supervisord (``tfd up``) and as Ray actors (``tfd ray up``, a one-node Ray cluster
with token auth), ``tfd up`` first in odd rounds and Ray first in even ones, so whatever the
order does (a warmer page cache, a box that drifts) lands on both alike over an even number of
rounds. Both run in one Linux network namespace (:mod:`bench.netns`; the Ray node has
its own PID namespace too, :mod:`bench.raynodes`), so both see the same network. Once the run
trains (the learner updates, the actor holds learned weights), the actor's env steps/s and the
learner's updates/s are read from ``tfd status`` over ``--window-s`` seconds. Just before each
layout and just after it, this process times the learner's update on resident tensors: their
mean is the baseline the learner's figure is a fraction of (fed/resident). Reported: each
figure under Ray over its figure under
``tfd up`` (targets >= 0.95).

Ray gives a service ``OMP_NUM_THREADS`` = the CPUs it asks for (``[ray]``): its ``torch`` then
uses that many threads. The bench asks for this machine's CPUs for the learner, the actor and
the replay, as ``tfd up`` leaves each all of them, so both layouts run the same threads (with
the replay on one thread, its samples reach the learner later). Needs root (namespaces) and the
``ray`` extra.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import zenoh

from bench import harness
from bench.learner_bench import resident_batch
from bench.netns import Host, Network, unavailable
from common import auth
from common import config as cfgmod
from common.config import Config
from services.up import status

RUN = "bench-e2e-ray"
PORT = 7447
SETTINGS = (
    "replay.min_size_transitions=200", "replay.samples_per_insert=-1", "viewer.enabled=false",
    "learner.publish_every_updates=5", "actor.chunk_steps=16",
)  # fmt: skip
TRAINED_S = 300.0


@dataclass
class EngineFigures:
    engine: str  # "tfd up", "ray"
    actor_steps_per_s: float
    learner_fed_updates_per_s: float
    learner_resident_updates_per_s: float

    @property
    def learner_ratio(self) -> float:
        return self.learner_fed_updates_per_s / self.learner_resident_updates_per_s


def resident_rate(config: Config, updates: int) -> float:
    """Updates/s of the learner on a resident batch, in this process."""
    from services.learner.update import Learner

    learner = Learner(config.learner)
    batch = resident_batch(config.learner.batch_size).to(learner.device)
    learner.update(batch)
    t0 = time.perf_counter()
    for _ in range(updates):
        learner.update(batch)
    return updates / (time.perf_counter() - t0)


def trained(s: dict[str, Any]) -> bool:
    actors = s.get("actors", [])
    return bool(
        s.get("learner", {}).get("updates", 0) > 0 and len(actors) == 1
        and actors[0]["weights_version"] >= 1
    )  # fmt: skip


def read(observer: Config) -> dict[str, Any]:
    """The run's status; an empty one while its router cannot be reached (starting)."""
    try:
        return status(observer, timeout_s=2.0)
    except zenoh.ZError:
        return {}


def window(observer: Config, seconds: float) -> tuple[float, float]:
    """The actor's env steps/s and the learner's updates/s over ``seconds`` of status."""
    deadline = time.monotonic() + TRAINED_S
    first = read(observer)
    while not trained(first):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the run did not train within {TRAINED_S:g} s: {first}")
        time.sleep(1.0)
        first = read(observer)
    t0 = time.monotonic()
    time.sleep(seconds)
    last = read(observer)
    dt = time.monotonic() - t0
    steps = last["actors"][0]["env_steps"] - first["actors"][0]["env_steps"]
    updates = last["learner"]["updates"] - first["learner"]["updates"]
    return steps / dt, updates / dt


def run_flags(tmp: Path, host: Host, flags: list[str]) -> list[str]:
    settings = [*SETTINGS, f"run.root_dir={tmp / 'runs'}", f"network.auth_dir={tmp / 'auth'}"]
    return [*flags, "--run", RUN, *(a for s in settings for a in ("--set", s))]


@contextlib.contextmanager
def under_up(tmp: Path, host: Host, flags: list[str]) -> Iterator[None]:
    """``tfd up --actors 1`` in ``host``, stopped with SIGTERM at the end."""
    argv = harness.tfd_argv("up", "--actors", "1", "--connect", f"tls/{host.address}:{PORT}",
                            *run_flags(tmp, host, flags))  # fmt: skip
    proc = host.popen(argv, tmp / "up.log")
    try:
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=120)


@contextlib.contextmanager
def under_ray(tmp: Path, host: Host, flags: list[str]) -> Iterator[None]:
    """A one-node Ray cluster in ``host`` and ``tfd ray up --actors 1``; ``tfd ray down`` and
    the node's end at the end."""
    from bench.raynodes import RayNode

    cpus = os.cpu_count() or 2
    node = RayNode.start(host, tmp, None, 3 * cpus)  # the learner's, the actor's, the replay's
    address = ["--address", f"{host.address}:6379", "--node-ip-address", host.address]
    try:
        ray = [f"ray.{k}_cpus={cpus}" for k in ("learner", "actor", "replay")]
        up = node.run(harness.tfd_argv("ray", "up", "--actors", "1", *address,
                                       *run_flags(tmp, host, flags),
                                       *(a for s in ray for a in ("--set", s))))  # fmt: skip
        if up.returncode != 0:
            raise RuntimeError(f"tfd ray up: {up.stderr[-2000:]}\n{node.said()[-2000:]}")
        yield
    finally:
        node.run(harness.tfd_argv("ray", "down", "--run", RUN, *address), timeout_s=120)
        node.remove()


def measure_engine(
    engine: str, config: Config, flags: list[str], window_s: float, updates: int
) -> EngineFigures:
    before = resident_rate(config, updates)
    with tempfile.TemporaryDirectory(prefix="tfd-bench-ray-") as folder, Network() as net:
        tmp = Path(folder)
        host = net.host("a")
        auth.init(tmp / "auth", [host.address])
        observer = cfgmod.load(None, None, [
            f"run.name={RUN}", f"network.connect=tls/{host.address}:{PORT}",
            f"network.auth_dir={tmp / 'auth'}", "network.timeout_s=3",
        ])  # fmt: skip
        layout = under_ray if engine == "ray" else under_up
        print(f"tfd bench e2e --engine ray: {engine}: starting", file=sys.stderr, flush=True)
        with layout(tmp, host, flags):
            steps, fed = window(observer, window_s)
    resident = (before + resident_rate(config, updates)) / 2  # around it: the box's drift halved
    return EngineFigures(engine, steps, fed, resident)


def run(args: argparse.Namespace, config: Config, flags: list[str]) -> int:
    why = unavailable()
    if why is not None:
        print(f"tfd bench e2e --engine ray: {why}", file=sys.stderr)
        return 2
    rounds: list[tuple[EngineFigures, EngineFigures]] = []
    for k in range(args.rounds):
        first, second = ("tfd up", "ray") if k % 2 == 0 else ("ray", "tfd up")
        figures = {e: measure_engine(e, config, flags, args.window_s, args.updates)
                   for e in (first, second)}  # fmt: skip
        rounds.append((figures["tfd up"], figures["ray"]))
    result = {
        "window_s": args.window_s,
        "rounds": [{"tfd_up": asdict(b), "ray": asdict(r)} for b, r in rounds],
        "ratios": {
            "actor_steps_per_s": sum(r.actor_steps_per_s for _, r in rounds)
            / sum(b.actor_steps_per_s for b, _ in rounds),
            "learner_fed_ratio": sum(r.learner_ratio for _, r in rounds)
            / sum(b.learner_ratio for b, _ in rounds),
        },
    }
    if args.json:
        harness.print_json(result, args)
    else:
        print(format_report(result))
    return 0


def format_report(result: dict[str, Any]) -> str:
    lines = []
    for k, r in enumerate(result["rounds"]):
        for name in ("tfd_up", "ray"):
            f = r[name]
            lines.append(
                f"round {k + 1} {f['engine']}: actor {f['actor_steps_per_s']:.1f} env steps/s; "
                f"learner {f['learner_fed_updates_per_s']:.2f} updates/s fed vs "
                f"{f['learner_resident_updates_per_s']:.2f} resident"
            )
    q = result["ratios"]
    lines.append(
        f"ray / tfd up: actor env steps/s {q['actor_steps_per_s']:.3f}, learner fed/resident "
        f"{q['learner_fed_ratio']:.3f} (targets >= 0.95)"
    )
    return "\n".join(lines)
