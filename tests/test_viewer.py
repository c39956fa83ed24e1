"""The Rerun viewer: recordings read back with the Rerun SDK's own reader, and the served web
viewer loaded by a real headless Chromium."""

from __future__ import annotations

import base64
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import rerun as rr
import zenoh
from rerun.chunk import RrdReader
from websockets.sync.client import connect

from bench.harness import free_port
from common import config as cfgmod
from common.bus import session_config
from common.config import NetworkConfig
from common.wire import EpisodeEnd, Frames, LearnerStatus, Poses
from services.actor.env import MultiRobotEnv
from services.actor.telemetry import frames_of, poses_of
from services.viewer.recorder import RerunDrawer, mosaic
from tests.conftest import actor_status, tfd
from tests.test_replay_service import RUN, Service, wait_alive

Rows = dict[str, list[dict[str, Any]]]


def read_recording(path: Path) -> Rows:
    """Entity path -> its rows in logging order, each a dict of column -> value."""
    rows: Rows = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()  # timeline columns (ns timestamps) are left out
        names = [n for n in batch.schema.names if ":" in n or n in ("step", "episode")]
        rows[chunk.entity_path].extend(batch.select(names).to_pylist())
    for entity in rows:  # in logging order: by step or episode, where the entity has one
        rows[entity].sort(key=lambda r: (r.get("step") or 0, r.get("episode") or 0))
    return rows


def test_mosaic_puts_top_crops_above_first_person_views() -> None:
    top = np.stack([np.full((4, 4), 10 + i, np.uint8) for i in range(3)])
    fpv = np.stack([np.full((4, 4), 20 + i, np.uint8) for i in range(3)])
    out = mosaic(top, fpv)
    assert out.shape == (10, 16)
    assert (out[:4, 6:10] == 11).all() and (out[6:, 12:16] == 22).all()
    assert (out[4:6] == 128).all() and (out[:, 4:6] == 128).all()


def test_recorder_keeps_every_point_of_each_episode_however_slowly_it_draws(
    tmp_path: Path,
) -> None:
    config = cfgmod.load("smoke", None, ["world.num_robots=2", "world.max_steps=12"])
    path = tmp_path / "unit.rrd"
    rec = rr.RecordingStream("tfdueling", recording_id="unit")
    rec.set_sinks(rr.FileSink(str(path)))
    # pose_hz so low that, but for episode starts, no pose is drawn: trajectories stay whole
    recorder = RerunDrawer(rec, config.world, pose_hz=1e-6)
    env = MultiRobotEnv(config.world, config.reward)
    lengths, step = [], 0
    try:
        for episode in range(3):
            obs, _ = env.reset(seed=episode)
            recorder.on_poses(poses_of(env, 0, episode, step))
            length = 0
            while env.agents:
                obs, _, _, _, _ = env.step({a: 0 for a in env.agents})
                step += 1
                length += 1
                recorder.on_poses(poses_of(env, 0, episode, step))
            lengths.append(length)
            recorder.on_frames(frames_of(obs, env.possible_agents, 0, episode, step))
            recorder.on_episode(EpisodeEnd(0, episode, 2, 0.5, episode == 1, 0, lengths[-1], step))
        env.reset(seed=99)
        recorder.on_poses(poses_of(env, 0, 3, step))  # already closed by its EpisodeEnd
        # the means not measured: NaN
        lag: dict[str, Any] = {"lag_versions_p95": 3.0, "lag_s_p95": 12.5}
        recorder.on_status(LearnerStatus(70, 7, 2.0, 3, loss=0.25, mean_q=1.0, **lag))
        recorder.on_status(actor_status(0, 500, 3, 5, 50.0))  # v5: lag 2
    finally:
        env.close()
    rec.flush(timeout_sec=10)
    rec.disconnect()
    rows = read_recording(path)
    for i in range(2):
        finished = rows[f"/world/actor_0/last_episode/robot_{i}"]
        assert [len(r["Points3D:positions"]) for r in finished] == [n + 1 for n in lengths]
    assert len(rows["/world/actor_0/robots"]) == 4  # drawn at each episode start only
    assert "/world/actor_0/scene/walls" in rows and "/world/actor_0/scene/floor" in rows
    assert len(rows["/world/actor_0/targets"][0]["Boxes3D:centers"]) == 2
    assert len(rows["/images/actor_0"]) == 3
    successes = [r["Scalars:scalars"][0] for r in rows["/plots/episodes/successes_last_100"]]
    assert successes == [0.0, 1.0, 1.0]
    assert [r["Scalars:scalars"][0] for r in rows["/plots/actors/actor_0/weights_lag"]] == [2.0]
    assert rows["/plots/actors/actor_0/throttled_s"] and rows["/plots/actors/actor_0/outage_s"]
    for name, value in lag.items():
        assert [r["Scalars:scalars"][0] for r in rows[f"/plots/learner/{name}"]] == [value]
    assert "/plots/learner/lag_s_mean" not in rows  # a figure that is not finite is not drawn


def test_an_episode_without_its_end_message_is_closed_by_the_next_one(tmp_path: Path) -> None:
    world = cfgmod.load("smoke", None, []).world
    path = tmp_path / "gap.rrd"
    recorder = RerunDrawer.to_file(path, world, "gap")
    targets = np.zeros((1, 2), np.float32)
    for step in range(3):
        pose = np.array([[step, 0.0, 0.0]], np.float32)
        recorder.on_poses(Poses(2, 0, step, pose, np.zeros((0, 3), np.float32), targets))
    start = np.array([[0.0, 1.0, 0.0]], np.float32)
    recorder.on_poses(Poses(2, 1, 3, start, np.zeros((0, 3), np.float32), targets))
    recorder.close()
    rows = read_recording(path)
    (closed,) = rows["/world/actor_2/last_episode/robot_0"]
    assert [p[0] for p in closed["Points3D:positions"]] == [0.0, 1.0, 2.0]
    assert rows["/world/actor_2/trajectory/robot_0"][-1]["Points3D:positions"][0][:2] == [0, 1]


def test_each_simulator_of_an_actor_is_an_arena_of_its_own(tmp_path: Path) -> None:
    """actor.envs = 2: actor 3's simulators 0 and 1 are drawn in two arenas side by side, each
    with its own trajectory, image and finished episode."""
    world = cfgmod.load("smoke", None, []).world
    path = tmp_path / "sims.rrd"
    recorder = RerunDrawer.to_file(path, world, "sims")
    targets, none = np.zeros((1, 2), np.float32), np.zeros((0, 3), np.float32)
    frames = np.zeros((1, 8, 8), np.uint8)
    for sim, episode in ((0, 0), (1, 1)):  # one episode numbering across the simulators
        for step in range(3):
            pose = np.array([[step + 10 * sim, 0.0, 0.0]], np.float32)
            recorder.on_poses(Poses(3, episode, step, pose, none, targets, sim=sim))
        recorder.on_frames(Frames(3, episode, 2, frames, frames, sim=sim))
        recorder.on_episode(EpisodeEnd(3, episode, 1, 1.0, True, 0, 2, 3, sim=sim))
    recorder.close()
    rows = read_recording(path)
    for name, first_x in (("actor_3", 0.0), ("actor_3_sim_1", 10.0)):
        (closed,) = rows[f"/world/{name}/last_episode/robot_0"]
        assert [p[0] for p in closed["Points3D:positions"]] == [first_x, first_x + 1, first_x + 2]
        assert f"/world/{name}/scene/floor" in rows and len(rows[f"/images/{name}"]) == 1
    shifts = [  # x of each arena's translation
        rows[f"/world/{n}"][0]["Transform3D:translation"][0][0]
        for n in ("actor_3", "actor_3_sim_1")
    ]
    assert shifts[0] == 0.0 and shifts[1] > world.arena_side_m  # side by side, not overlapping
    texts = [r["TextLog:text"][0] for r in rows["/log"]]
    assert texts[0].startswith("actor 3 episode 0") and texts[1].startswith(
        "actor 3 simulator 1 episode 1"
    )


def test_a_taken_port_is_a_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = tfd("viewer", "--set", f"viewer.grpc_port={port}", "--seconds", "1", timeout=60)
    assert out.returncode == 2
    assert f"127.0.0.1:{port} (viewer.grpc_port)" in out.stderr and "--set viewer" in out.stderr
    refused = tfd("viewer", "--no-serve", timeout=60)
    assert refused.returncode == 2 and "--no-serve needs --save" in refused.stderr


def test_bad_messages_are_counted_per_key_and_the_viewer_keeps_drawing(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from common.wire import decode_status, encode
    from services.viewer.inbox import Inbox
    from services.viewer.node import ViewerNode

    config = cfgmod.load("smoke", None, ["world.num_robots=2", "run.name=bad"])
    node = ViewerNode(config, save=tmp_path / "bad.rrd", serve=False)
    node.rec.set_sinks(rr.FileSink(str(tmp_path / "bad.rrd")))
    node.recorder = RerunDrawer(node.rec, config.world, max_actors=2)
    f32 = np.float32

    def poses(actor: int, episode: int, step: int, robots: int = 2) -> bytes:
        pose = np.full((robots, 3), 0.1 * step, f32)
        t = np.zeros((robots, 2), f32)
        return encode(Poses(actor, episode, step, pose, np.zeros((0, 3), f32), t))

    node.draw("poses", b"\xc1 not msgpack")
    node.draw("frames", poses(0, 0, 0))  # valid, but not a Frames
    nan_rate = actor_status(0, 5, 0, -1, float("nan"))
    node.draw("status", encode(nan_rate), node.status_key("tfd/bad/status/actor/0"))
    node.draw("stats", encode(nan_rate))  # only the replay's stats come on replay/stats
    node.draw("status", b"\x00", node.status_key("tfd/bad/status/nobody/7"))
    for step in range(3):
        node.draw("poses", poses(0, 0, step))
    node.draw("poses", poses(0, 0, 3, robots=3))  # another robot count: a new trajectory
    node.draw("poses", poses(0, 1, 4))  # back to 2 robots: robot 2's entities are cleared
    for step in range(3):
        node.draw("poses", poses(1, 0, step))
    node.draw("poses", poses(2, 0, 0))  # a third actor, past max_actors=2: refused, on its key
    for step in range(2):  # actor 1 restarts: its step count goes back, same episode number
        node.draw("poses", poses(1, 0, step))
    episode_end = encode(EpisodeEnd(1, 0, 2, 1.0, True, 0, 1, 1))
    with monkeypatch.context() as patch, caplog.at_level(logging.ERROR, logger="tfd.viewer"):
        patch.setattr(node.recorder, "on_episode", lambda msg: 1 / 0)
        node.draw("episode", episode_end)  # a bug of ours while drawing a valid message
    assert "ZeroDivisionError" in caplog.text and "Traceback" in caplog.text
    node.draw("episode", episode_end)  # the view goes on
    status = node.status()
    assert status.rejected == {
        "telemetry/poses": 2, "telemetry/frames": 1, "replay/stats": 1, "status/other": 1,
        "draw": 1,
    }  # fmt: skip
    assert status.drawn == 12  # the NaN rate is ignored, not an error
    assert decode_status(encode(status)) == status
    node.recorder.close()
    rows = read_recording(tmp_path / "bad.rrd")
    first = rows["/world/actor_0/last_episode/robot_0"]
    assert [len(r["Points3D:positions"]) for r in first] == [3, 1]  # then the 3-robot episode
    restarted = rows["/world/actor_1/last_episode/robot_0"]
    assert [len(r["Points3D:positions"]) for r in restarted] == [3, 2]
    assert "/world/actor_2/robots" not in rows
    gone = rows["/world/actor_0/trajectory/robot_2"]
    assert len(gone) == 2 and any(k.startswith("Clear:") for k in gone[-1])

    inbox = Inbox(poses_max=2, max_bytes=8)
    for k in range(4):
        inbox.put("poses", bytes([k]), "p")
    inbox.put("episode", b"e", "e")
    assert inbox.dropped == 2 and inbox.get(0.0) == ("episode", b"e", "e")
    assert inbox.get(0.0) == ("poses", b"\x00", "p") and len(inbox) == 1
    inbox.put("frames", b"f" * 7, "f")  # 8 bytes held: at the bound
    inbox.put("episode", b"e", "e")  # beyond it, whatever the count
    assert inbox.dropped == 3 and len(inbox) == 2 and inbox.bytes == 8


def test_eval_record_writes_every_test_episode(tmp_path: Path) -> None:
    from services.learner import checkpoint
    from services.learner.update import Learner

    saved = cfgmod.load("smoke", None, ["world.num_robots=2", "world.max_steps=8"])
    ckpt = tmp_path / "untrained.safetensors"
    checkpoint.save(ckpt, Learner(saved.learner), {"global_step": 0}, cfgmod.to_toml(saved))
    path = tmp_path / "eval.rrd"
    out = tfd("eval", "--checkpoint", str(ckpt), "--episodes", "3", "--json", "--record", str(path))
    assert out.returncode == 0, out.stderr
    rows = read_recording(path)
    lengths = [int(r["Scalars:scalars"][0]) for r in rows["/plots/episodes/length"]]
    assert len(lengths) == 3 and json.loads(out.stdout)["mean_steps"] == sum(lengths) / 3
    for i in range(2):
        finished = rows[f"/world/actor_0/last_episode/robot_{i}"]
        assert [len(r["Points3D:positions"]) for r in finished] == [n + 1 for n in lengths]
    assert len(rows["/world/actor_0/robots"]) == sum(lengths) + 3  # every pose is drawn
    assert rows["/images/actor_0"]


class Proc:
    """A `tfd` service in a subprocess whose log is printed when the test ends."""

    def __init__(self, name: str, root: Path, *args: str) -> None:
        self.log = root / f"{name}.log"
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *args], stdout=out, stderr=out
            )

    def stop(self, timeout: float = 30) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        print(f"--- {self.log.name}\n{self.log.read_text(errors='replace')}")


def wait_token(s: zenoh.Session, key: str, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in s.liveliness().get(key, timeout=1.0)):
            return
        time.sleep(0.3)
    raise TimeoutError(f"no liveliness token {key}")


def established(port: int) -> int:
    """TCP connections to ``port`` on this machine in state ESTABLISHED (from /proc/net/tcp)."""
    count = 0
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[1].split(":")[1], 16) == port and fields[3] == "01":
            count += 1
    return count


def listening(port: int) -> list[str]:
    """The addresses TCP ``port`` is listened on, on this machine (/proc/net/tcp and tcp6)."""
    found = []
    for family, table in ((socket.AF_INET, "tcp"), (socket.AF_INET6, "tcp6")):
        path = Path("/proc/net") / table
        for line in path.read_text().splitlines()[1:] if path.exists() else []:
            fields = line.split()
            addr, hex_port = fields[1].split(":")
            if int(hex_port, 16) == port and fields[3] == "0A":  # LISTEN
                raw = bytes.fromhex(addr)  # 32-bit words, each in host (little-endian) order
                found.append(
                    socket.inet_ntop(
                        family, b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                    )
                )
    return found


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (zombies left out)."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        if fields[0] != "Z" and int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def start_viewer(root: Path, name: str, web: int, grpc: int) -> tuple[Proc, int]:
    """`tfd viewer` on 127.0.0.1 (a peer: no router needed) once both its ports listen and it
    has said so (``open <url>``: its own wait for its server is over), and the pid of its Rerun
    server."""
    viewer = Proc(
        name, root, "viewer", "--set", "run.name=viewer-bind", "--set", f"run.root_dir={root}",
        "--set", "network.mode=peer", "--set", f"network.connect=tcp/127.0.0.1:{free_port()}",
        "--set", "viewer.host=127.0.0.1", "--set", f"viewer.web_port={web}",
        "--set", f"viewer.grpc_port={grpc}",
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not (
        listening(web) and listening(grpc) and "tfd viewer: open " in viewer.log.read_text()
    ):
        assert viewer.proc.poll() is None, "the viewer exited"
        assert time.monotonic() < deadline, "the viewer's ports never listened"
        time.sleep(0.2)
    (server,) = children(viewer.proc.pid)
    return viewer, server


def gone(*ports: int, timeout: float = 15) -> bool:
    deadline = time.monotonic() + timeout
    while any(listening(p) for p in ports) and time.monotonic() < deadline:
        time.sleep(0.2)
    return not any(listening(p) for p in ports)


def test_the_page_and_the_data_port_listen_on_viewer_host_alone(tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    viewer, server = start_viewer(tmp_path, "viewer", web, grpc)
    try:
        assert listening(web) == ["127.0.0.1"] and listening(grpc) == ["127.0.0.1"]
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as page:
            assert page.status == 200 and "html" in page.headers["Content-Type"]
        assert os.getpgid(server) == os.getpgid(viewer.proc.pid)  # stopped as a group
        assert viewer.stop() == 0
        assert gone(web, grpc) and not children(viewer.proc.pid)
    finally:
        viewer.kill()


def test_the_rerun_server_lives_and_dies_with_the_viewer(tmp_path: Path) -> None:
    web, grpc = free_port(), free_port()
    viewer, server = start_viewer(tmp_path, "viewer", web, grpc)
    try:  # the server gone on its own: the viewer says so and exits 1, to be restarted
        os.kill(server, signal.SIGKILL)
        assert viewer.proc.wait(timeout=60) == 1
        assert "the Rerun server (web viewer and data port) was killed by SIGKILL" in (
            viewer.log.read_text()
        )
    finally:
        viewer.kill()
    viewer, server = start_viewer(tmp_path, "viewer2", web, grpc)
    try:  # the viewer killed outright: its server goes too (PR_SET_DEATHSIG)
        viewer.proc.kill()
        viewer.proc.wait(timeout=30)
        assert gone(web, grpc), "the Rerun server outlived the viewer"
    finally:
        viewer.kill()
        if not gone(web, grpc, timeout=0):
            os.kill(server, signal.SIGKILL)


class Browser:
    """Headless Chromium driven over the DevTools protocol (software rendering, no GPU)."""

    def __init__(self, binary: str) -> None:
        self.debug_port = free_port()
        self.profile = tempfile.mkdtemp(prefix="tfd-chromium-")
        args = [
            binary, "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader",
            "--use-angle=swiftshader", f"--user-data-dir={self.profile}",
            f"--remote-debugging-port={self.debug_port}", "--window-size=1600,1000",
            "about:blank",
        ]  # fmt: skip
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        pages: list[dict[str, Any]] = []
        while not pages and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.debug_port}/json") as r:
                    pages = [t for t in json.load(r) if t["type"] == "page"]
            except OSError:
                time.sleep(0.3)
        assert pages, "chromium did not open its DevTools port"
        self._connection = connect(pages[0]["webSocketDebuggerUrl"], max_size=None)
        self.ws = self._connection.__enter__()
        self.calls = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.calls += 1
        self.ws.send(json.dumps({"id": self.calls, "method": method, "params": params}))
        while True:
            reply: dict[str, Any] = json.loads(self.ws.recv(timeout=60))
            if reply.get("id") == self.calls:
                assert "error" not in reply, reply
                return reply["result"]  # type: ignore[no-any-return]

    def close(self) -> None:
        self._connection.__exit__(None, None, None)
        self.proc.terminate()
        self.proc.wait(timeout=20)
        shutil.rmtree(self.profile, ignore_errors=True)


def test_a_live_run_is_served_to_a_browser_and_recorded_whole(tmp_path: Path) -> None:
    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    assert binary, "chromium is missing: `make test` installs it (apt-get install chromium)"
    port, web, grpc = free_port(), free_port(), free_port()
    common = [
        "--preset", "smoke", "--set", f"run.name={RUN}", "--set", f"run.root_dir={tmp_path}",
        "--set", f"network.connect=tcp/127.0.0.1:{port}", "--set", "world.num_robots=2",
        "--set", "world.max_steps=25",
    ]  # fmt: skip
    replay = Service(tmp_path, port)
    replay.start()
    save = tmp_path / "live.rrd"
    viewer = Proc(
        "viewer", tmp_path, "viewer", "--save", str(save), *common,
        "--set", f"viewer.web_port={web}", "--set", f"viewer.grpc_port={grpc}",
        "--set", "viewer.poll_s=0.5",
    )  # fmt: skip
    actor: Proc | None = None
    browser: Browser | None = None
    try:
        with zenoh.open(
            session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
        ) as s:
            wait_alive(s)
            wait_token(s, f"tfd/{RUN}/alive/viewer/0")
            steps = 150
            actor = Proc(
                "actor", tmp_path, "actor", "--steps", str(steps), *common,
                "--set", "actor.image_period_s=0.2", "--set", "actor.drain_s=30",
            )  # fmt: skip
            assert actor.proc.wait(timeout=180) == 0
        browser = Browser(binary)
        browser.call("Page.enable")
        url = cfgmod.load(
            None, None, [f"viewer.web_port={web}", f"viewer.grpc_port={grpc}"]
        ).viewer.url
        browser.call("Page.navigate", url=url)
        deadline = time.monotonic() + 90
        while established(grpc) == 0 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert established(grpc) > 0, "the web viewer page never connected to the data port"
        time.sleep(10)  # let the software rasteriser draw the scene
        shot = base64.b64decode(browser.call("Page.captureScreenshot", format="png")["data"])
        (tmp_path / "viewer.png").write_bytes(shot)
        shutil.copy(tmp_path / "viewer.png", Path(tempfile.gettempdir()) / "tfd-viewer.png")
        image = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[1] == 1600 and image.std() > 10
        assert viewer.stop() == 0
    finally:
        if browser is not None:
            browser.close()
        for proc in (actor, viewer):
            if proc is not None:
                proc.kill()
        replay.stop()
    rows = read_recording(save)
    lengths = [int(r["Scalars:scalars"][0]) for r in rows["/plots/episodes/length"]]
    assert len(lengths) >= 3 and sum(lengths) <= steps
    for i in range(2):
        finished = rows[f"/world/actor_0/last_episode/robot_{i}"]
        assert [len(r["Points3D:positions"]) for r in finished] == [n + 1 for n in lengths]
        assert rows[f"/world/actor_0/trajectory/robot_{i}"]
    assert "/world/actor_0/scene/walls" in rows and rows["/world/actor_0/targets"]
    assert len(rows["/images/actor_0"]) >= 2
    assert rows["/plots/replay/size"] and rows["/plots/actors/actor_0/steps_per_s"]


def test_bench_viewer_json_shape() -> None:
    out = tfd("bench", "viewer", "--actors", "2", "--rate", "20", "--seconds", "3", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["drawn"] > 0 and data["dropped"] == 0 and len(data["rss_mb"]) >= 2
    assert data["put_ratio"] > 0 and data["published_per_s_with"] > 0
