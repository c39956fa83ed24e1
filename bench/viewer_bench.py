"""``tfd bench viewer``: the live view under a flood of telemetry, against no viewer at all.

Simulated actors (no simulator: random-walk poses of the configured world, a new episode every
``world.max_steps``) publish ``Poses`` each step and ``Frames`` once a second through a real
``tfd router``: first with nobody listening (the baseline), then to a real ``tfd viewer``, then
to that viewer frozen by SIGSTOP. It reports what an actor pays per publication in each case
(fire-and-forget: a stuck viewer must not make publishing slower), what the viewer drew and
dropped, and its resident memory once a second, that of the viewer process and of its Rerun
server child together (the server holds the data for the browser: it must level off near
``viewer.memory_limit`` plus the processes' own size, not keep growing;
--set viewer.memory_limit=64MiB shows it sooner).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bench import harness
from common.cliargs import add_config_args, resolve
from common.config import Config
from common.wire import Frames, Keys, Poses, ViewerStatus, encode

RUN = "bench-viewer"


@dataclass
class ViewerBench:
    actors: int
    steps_per_s_each: float
    seconds: float
    memory_limit: str
    published_per_s_without: float
    published_per_s_with: float
    put_us_without: float  # mean time of one Poses put, nobody subscribed
    put_us_with: float  # ... with the viewer subscribed
    put_ratio: float  # with / without
    put_us_frozen: float  # ... with the viewer subscribed but stopped (SIGSTOP): a stuck viewer
    frozen_ratio: float  # frozen / with: fire-and-forget means near 1, never a stall
    drawn: int
    dropped: int
    rss_mb: list[float]  # the viewer's resident memory, once a second
    rss_growth_mb_per_min_last_half: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Tally:
    sent: int = 0
    puts: int = 0
    put_s: float = 0.0
    elapsed_s: float = 0.0

    @property
    def per_s(self) -> float:
        return self.sent / max(self.elapsed_s, 1e-9)

    @property
    def put_us(self) -> float:
        return self.put_s / max(self.puts, 1) * 1e6


def _publish(
    session: zenoh.Session,
    config: Config,
    actors: int,
    rate_hz: float,
    seconds: float,
    tally: _Tally,
    first_step: int = 0,
) -> int:
    """Publish for ``seconds`` into ``tally``; returns the next step."""  # fmt: skip
    keys, world = Keys(RUN), config.world
    drop = zenoh.CongestionControl.DROP
    poses_pub = session.declare_publisher(keys.telemetry_poses, congestion_control=drop)
    frames_pub = session.declare_publisher(keys.telemetry_frames, congestion_control=drop)
    rng = np.random.default_rng(0)
    n, half = world.num_robots, world.arena_side_m / 2 - 0.5
    robots = rng.uniform(-half, half, (actors, n, 3)).astype(np.float32)
    movers = rng.uniform(-half, half, (actors, world.num_moving_obstacles, 3)).astype(np.float32)
    targets = rng.uniform(-half, half, (n, 2)).astype(np.float32)
    frames = rng.integers(0, 255, (n, world.image_px, world.image_px), dtype=np.uint8)
    episode_steps = world.max_steps
    step = first_step
    start = time.monotonic()
    while (now := time.monotonic()) - start < seconds:
        for a in range(actors):
            robots[a, :, :2] = np.clip(robots[a, :, :2] + rng.normal(0, 0.05, (n, 2)), -half, half)
            episode = step // episode_steps
            msg = encode(Poses(a, episode, step, robots[a], movers[a], targets))
            t = time.perf_counter()
            poses_pub.put(msg)
            tally.put_s += time.perf_counter() - t
            tally.puts += 1
            if step % max(1, int(rate_hz)) == 0:
                frames_pub.put(encode(Frames(a, episode, step, frames, frames)))
                tally.sent += 1
            tally.sent += 1
        step += 1
        pause = start + (step - first_step) / rate_hz - now
        if pause > 0:
            time.sleep(pause)
    tally.elapsed_s += time.monotonic() - start
    del poses_pub, frames_pub
    return step


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
        if ppid == pid:
            kids.append(int(stat.parent.name))
    return kids


def _rss_mb(pid: int) -> float:
    """The resident memory of ``pid`` and its children (the viewer and its Rerun server)."""
    total = 0
    for each in (pid, *_children(pid)):
        try:
            lines = Path(f"/proc/{each}/status").read_text().splitlines()
        except OSError:
            continue
        total += sum(int(line.split()[1]) for line in lines if line.startswith("VmRSS:"))
    return total / 1024 if total else float("nan")


def _viewer_status(session: zenoh.Session) -> dict[str, float]:
    key = Keys(RUN).status("viewer")
    status = harness.query_status(session, key, ViewerStatus, timeout_s=5.0)
    if status is None:
        return {}
    return {k: float(v) for k, v in asdict(status).items() if isinstance(v, int | float)}


def _start_viewer(config: Config, root: str, port: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        harness.tfd_argv(
            "viewer", "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
            "--set", f"network.connect={harness.loopback(port)}",
            "--set", f"viewer.web_port={harness.free_port()}",
            "--set", f"viewer.grpc_port={harness.free_port()}",
            "--set", f"viewer.memory_limit={config.viewer.memory_limit}",
            "--set", f"world.num_robots={config.world.num_robots}",
        ),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def _publish_watching(
    session: zenoh.Session,
    config: Config,
    viewer: subprocess.Popen[bytes],
    actors: int,
    rate_hz: float,
    seconds: float,
    tally: _Tally,
) -> tuple[list[float], int]:
    """Publish in one-second slices, reading the viewer's RSS in between; returns the RSS
    readings (MB) and the next step."""
    rss: list[float] = []
    stop, step = time.monotonic() + seconds, 0
    while time.monotonic() < stop:
        slice_s = min(1.0, stop - time.monotonic())
        step = _publish(session, config, actors, rate_hz, slice_s, tally, step)
        rss.append(round(_rss_mb(viewer.pid), 1))
    return rss, step


def measure(config: Config, actors: int, rate_hz: float, seconds: float) -> ViewerBench:
    port = harness.free_port()
    root = tempfile.mkdtemp(prefix="tfd-bench-viewer-")
    procs = [
        subprocess.Popen(
            harness.tfd_argv("router", "--set", f"network.listen={harness.loopback(port)}"),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    without, with_viewer, frozen = _Tally(), _Tally(), _Tally()
    try:
        time.sleep(2)
        with harness.open_session(port) as session:
            print("bench viewer: publishing with no viewer", file=sys.stderr, flush=True)
            _publish(session, config, actors, rate_hz, seconds, without)
            viewer = _start_viewer(config, root, port)
            procs.append(viewer)
            deadline = time.monotonic() + 60
            while not _viewer_status(session) and time.monotonic() < deadline:
                time.sleep(0.5)
            print("bench viewer: publishing to the viewer", file=sys.stderr, flush=True)
            rss, step = _publish_watching(
                session, config, viewer, actors, rate_hz, seconds, with_viewer
            )
            time.sleep(2)  # let the viewer drain its queue
            status = _viewer_status(session)
            print("bench viewer: publishing to a stopped viewer", file=sys.stderr, flush=True)
            os.kill(viewer.pid, signal.SIGSTOP)
            try:
                _publish(session, config, actors, rate_hz, min(seconds, 20.0), frozen, step)
            finally:
                os.kill(viewer.pid, signal.SIGCONT)
    finally:
        harness.stop(*reversed(procs), timeout_s=30)
    half = rss[len(rss) // 2 :]
    growth = (half[-1] - half[0]) / max(len(half) - 1, 1) * 60 if len(half) > 1 else 0.0
    return ViewerBench(
        actors=actors, steps_per_s_each=rate_hz, seconds=seconds,
        memory_limit=config.viewer.memory_limit,
        published_per_s_without=round(without.per_s), published_per_s_with=round(with_viewer.per_s),
        put_us_without=without.put_us, put_us_with=with_viewer.put_us,
        put_ratio=with_viewer.put_us / max(without.put_us, 1e-9), put_us_frozen=frozen.put_us,
        frozen_ratio=frozen.put_us / max(with_viewer.put_us, 1e-9),
        drawn=int(status.get("drawn", 0)),
        dropped=int(status.get("dropped", 0)), rss_mb=rss,
        rss_growth_mb_per_min_last_half=round(growth, 2),
    )  # fmt: skip


def format_report(r: ViewerBench) -> str:
    return "\n".join([
        f"{r.actors} simulated actors x {r.steps_per_s_each:g} steps/s, {r.seconds:g} s each way",
        f"publish cost per Poses: {r.put_us_without:.1f} us with no viewer, "
        f"{r.put_us_with:.1f} us with the viewer (ratio {r.put_ratio:.2f}), "
        f"{r.put_us_frozen:.1f} us with the viewer stopped (ratio to running "
        f"{r.frozen_ratio:.2f})",
        f"viewer drew {r.drawn} messages, dropped {r.dropped}",
        f"viewer RSS (memory_limit {r.memory_limit}): start {r.rss_mb[0]:.0f} MB, "
        f"peak {max(r.rss_mb):.0f} MB, end {r.rss_mb[-1]:.0f} MB, growth over the last half "
        f"{r.rss_growth_mb_per_min_last_half:.1f} MB/min",
    ])  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actors", type=int, default=8, help="simulated actors (8)")
    parser.add_argument("--rate", type=float, default=100.0, help="steps/s of each (100)")
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds each way (60)")
    harness.add_json_args(parser)
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    result = measure(resolve(args), args.actors, args.rate, args.seconds)
    harness.print_result(result, args, format_report)
    return 0
