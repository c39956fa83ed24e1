"""``tfd viewer``: the run's telemetry from Zenoh, drawn live in Rerun's web viewer.

The node subscribes to the actors' poses, frames and episode ends and to the replay's stats, and
asks every service for its figures each ``viewer.poll_s``. Zenoh callbacks only enqueue (never
block: a slow viewer drops messages and counts them, and the actors publish poses and frames
fire-and-forget, so they never wait for it); one loop decodes and draws. A payload that fails
validation is counted per key (``rejected`` in the viewer's status) and skipped; a message that
fails to draw (a bug) is logged with its traceback and counted under ``draw``: neither stops it.

The web page (``viewer.web_port``) and the data (Rerun gRPC, ``viewer.grpc_port``, bounded by
``viewer.memory_limit``: the oldest data goes first) are served by the Rerun CLI that ships in
the wheel, run as a child process bound to ``viewer.host`` alone (the SDK's own web server would
listen on every interface); the node logs into it as a gRPC client. The child stops with the
node, dies with it (``PR_SET_DEATHSIG``, same process group), and if it exits on its own the
node stops with exit code 1, for its supervisor to restart it. ``--save FILE.rrd`` also records
everything to a file; ``--no-serve`` starts no child.
"""

from __future__ import annotations

import collections
import ctypes
import functools
import importlib.util
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from common.bus import ask_status
from common.config import Config, ViewerConfig
from common.service import Outcome, Served, ServiceNode
from common.wire import (
    STATUS_TYPES,
    EpisodeEnd,
    Frames,
    Poses,
    ReplayStatus,
    Status,
    ViewerStatus,
    WireError,
    decode_status,
)
from services.viewer.recorder import RefusedError, RerunDrawer

log = logging.getLogger("tfd.viewer")
DRAIN_S = 5.0  # on stop, how long the queued messages are still drawn
LOGGED_FAILURES = 5  # draw failures logged with their traceback; then one in a thousand
SERVER_START_S = 30.0  # how long the Rerun server may take to listen on both ports
SERVER_STOP_S = 5.0  # after SIGTERM, before SIGKILL
GROUP_STOP_S = 1.0  # a server exit this close to our own stop is that stop (a group signal)
PR_SET_DEATHSIG = 1  # prctl(2): the signal a child gets when its parent dies
# what each kind of inbox message decodes as (None: any service's status)
EXPECTED: dict[str, type[Poses | Frames | EpisodeEnd | ReplayStatus] | None] = {
    "poses": Poses,
    "frames": Frames,
    "episode": EpisodeEnd,
    "stats": ReplayStatus,  # the replay's stats, published
    "status": None,  # a status reply, from any service
}


def port_in_use(host: str, port: int, key: str) -> str | None:
    """Why ``viewer.<key>`` cannot be listened on, or None when it is free."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            return (
                f"cannot listen on {host}:{port} (viewer.{key}): {exc.strerror}; is another "
                f"viewer running? choose another with --set viewer.{key}=PORT"
            )
    return None


def connect_host(host: str) -> str:
    """The address this machine reaches a server bound to ``host`` at (a wildcard: loopback)."""
    return {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)


def rerun_cli() -> str:
    """The Rerun CLI binary of the ``rerun-sdk`` wheel (``RERUN_CLI_PATH`` overrides it, as for
    the wheel's ``rerun`` script). Run directly, not through that script: the script is a Python
    process that runs the binary as its own child and passes no SIGTERM on to it."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        return "rerun"  # not installed with the SDK: from PATH, if anywhere
    return str(Path(spec.origin).with_name("rerun"))


def _die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the child sent SIGTERM when this process dies (Linux
    ``PR_SET_DEATHSIG``), also by SIGKILL or a crash; ``None`` elsewhere. Strictly the signal
    comes when the forking thread ends: :meth:`ViewerNode.serve` runs on the main thread."""
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up before the fork, not in the child
    parent, sigterm = os.getpid(), int(signal.SIGTERM)

    def arm() -> None:  # in the child, between fork and exec
        prctl(PR_SET_DEATHSIG, sigterm)
        if os.getppid() != parent:  # the parent died before the line above
            os._exit(1)

    return arm


def _exit_code(code: int) -> str:
    if code >= 0:
        return f"exited with code {code}"
    try:
        return f"was killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"was killed by signal {-code}"


class RerunServer:
    """The Rerun CLI as a child process: the web viewer page on ``viewer.web_port`` and the data
    (Rerun gRPC, which the page reads and this node logs to) on ``viewer.grpc_port``, both bound
    to ``viewer.host`` alone, keeping at most ``viewer.memory_limit`` of data. The child stays
    in this process's group (supervisord stops and kills the viewer as a group) and is sent
    SIGTERM if this process dies."""

    def __init__(self, vc: ViewerConfig) -> None:
        self.vc = vc
        self.proc: subprocess.Popen[bytes] | None = None

    def argv(self) -> list[str]:
        vc = self.vc
        argv = [
            rerun_cli(), "--serve-web", "--bind", vc.host, "--web-viewer-port", str(vc.web_port),
            "--port", str(vc.grpc_port), "--server-memory-limit", vc.memory_limit,
        ]  # fmt: skip
        if vc.host not in ("127.0.0.1", "localhost", "::1"):
            # Rerun lets only pages from localhost read the data: allow the page it serves too
            argv += ["--cors-allow-origin", f"http://{vc.host}:{vc.web_port}"]
        return argv

    @property
    def url(self) -> str:
        """Where this node logs to."""
        host = connect_host(self.vc.host)
        return f"rerun+http://{f'[{host}]' if ':' in host else host}:{self.vc.grpc_port}/proxy"

    def start(self, stop: threading.Event) -> str | None:
        """Start the child and wait until it listens on both ports (or ``stop``); why it could
        not, or None."""
        argv = self.argv()
        try:
            # the preexec_fn is safe with threads: between fork and exec it calls prctl(2),
            # looked up before the fork, and getppid(2); it takes no lock
            arm = _die_with_parent()
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, preexec_fn=arm)  # noqa: PLW1509
        except OSError as exc:
            return f"cannot start the Rerun server {argv[0]}: {exc.strerror}"
        host, deadline = connect_host(self.vc.host), time.monotonic() + SERVER_START_S
        waiting = [self.vc.grpc_port, self.vc.web_port]
        while waiting and not stop.is_set():
            if (code := self.proc.poll()) is not None:
                return f"the Rerun server {_exit_code(code)} before it listened"
            if time.monotonic() > deadline:
                return f"the Rerun server did not listen on {host}:{waiting[0]} in time"
            try:
                socket.create_connection((host, waiting[0]), timeout=1.0).close()
                waiting.pop(0)
            except OSError:
                stop.wait(0.05)
        return None

    def exited(self) -> int | None:
        """The child's exit code once it has exited, else None."""
        return None if self.proc is None else self.proc.poll()

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after :data:`SERVER_STOP_S`."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=SERVER_STOP_S)
        except subprocess.TimeoutExpired:
            log.warning("the Rerun server did not stop in %g s: killed", SERVER_STOP_S)
            self.proc.kill()
            self.proc.wait()


class Inbox:
    """What the Zenoh callbacks hand to the drawing loop, never blocking them.

    Three bounded queues, taken in order: episode ends and stats first (few, and the plots need
    every one), then frames, then poses. Beyond a bound (messages per queue, and
    :attr:`MAX_BYTES` of payloads in all) new messages are dropped and counted: under overload
    the view loses poses and images, not episode results. Items are ``(kind, payload, key)``.
    """

    FRAMES_MAX = 64  # frames are the big messages (a few tens of KB each)
    MAX_BYTES = 256 * 1024 * 1024  # above MAX_MESSAGE_BYTES: any message fits an empty inbox

    def __init__(self, poses_max: int, max_bytes: int = MAX_BYTES) -> None:
        self.limits = {"events": 100 * poses_max, "frames": self.FRAMES_MAX, "poses": poses_max}
        self.queues: dict[str, collections.deque[tuple[str, bytes, str]]] = {
            name: collections.deque() for name in self.limits
        }
        self.cond = threading.Condition()
        self.max_bytes, self.bytes = max_bytes, 0
        self.dropped = 0

    def put(self, kind: str, payload: bytes, key: str = "") -> None:
        lane = "poses" if kind == "poses" else "frames" if kind == "frames" else "events"
        with self.cond:
            queue = self.queues[lane]
            if len(queue) >= self.limits[lane] or self.bytes + len(payload) > self.max_bytes:
                self.dropped += 1
                return
            queue.append((kind, payload, key))
            self.bytes += len(payload)
            self.cond.notify()

    def get(self, timeout_s: float) -> tuple[str, bytes, str] | None:
        with self.cond:
            if not any(self.queues.values()):
                self.cond.wait(timeout_s)
            for lane in self.queues.values():
                if lane:
                    item = lane.popleft()
                    self.bytes -= len(item[1])
                    return item
        return None

    def __len__(self) -> int:
        with self.cond:
            return sum(len(q) for q in self.queues.values())


class ViewerNode(ServiceNode):
    """Zenoh subscriptions feeding a :class:`RerunDrawer` through an :class:`Inbox`."""

    def __init__(self, config: Config, save: Path | None = None, serve: bool = True) -> None:
        super().__init__(config, "viewer")
        self.save, self.serve_web = save, serve
        self.inbox = Inbox(config.viewer.queue_messages)
        self.drawn = self.unsaid = self.failures = 0
        self.rec = rr.RecordingStream("tfdueling", recording_id=config.run.name)
        self.recorder: RerunDrawer | None = None  # made once the sinks are set
        self.server: RerunServer | None = None  # serving the web viewer, from serve() on
        self.failure: str | None = None  # why the node stopped on its own: the server exited
        self._deadline: float | None = None  # serve()'s max_seconds, from its start
        self._subs: list[object] = []  # the telemetry subscribers of the session
        self._poller: threading.Thread | None = None  # status polls, for the plots
        self.key_of = {  # the key each kind of message is received on, for draw() calls
            "poses": self.keys.telemetry_poses,
            "frames": self.keys.telemetry_frames,
            "episode": self.keys.telemetry_episodes,
            "stats": self.keys.stats,
            "status": f"{self.keys.prefix}/status",
        }
        self._services = {t.service for t in STATUS_TYPES.values()}

    def _put(self, kind: str, sample: zenoh.Sample) -> None:
        self.inbox.put(kind, sample.payload.to_bytes(), str(sample.key_expr))

    @property
    def dropped(self) -> int:
        return self.inbox.dropped + self.unsaid

    def _sinks(self) -> list[Any]:
        sinks: list[Any] = []
        if self.server is not None:
            sinks.append(rr.GrpcSink(self.server.url))
        if self.save is not None:
            self.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save)))
        return sinks

    def status_key(self, key: str) -> str:
        """A status reply's key as counted: ``status/<service>``, or ``status/other`` for no
        service this build knows (whatever peers answer on, the counted keys stay few)."""
        service = self.keys.named(key).split("/")[0]
        return f"{self.keys.prefix}/status/{service if service in self._services else 'other'}"

    def _poll(self, session: zenoh.Session) -> None:
        """Every ``poll_s``: each service's status reply, for the learner and actor plots."""
        while not self.stop.wait(self.config.viewer.poll_s):
            for reply in ask_status(session, self.keys.every_status, self.config.viewer.poll_s):
                if reply.ok is not None:
                    key = self.status_key(str(reply.ok.key_expr))
                    self.inbox.put("status", reply.ok.payload.to_bytes(), key)

    def _watch(self, server: RerunServer) -> None:
        """If the Rerun server exits on its own, say so and stop the node (:attr:`failure`)."""
        while (code := server.exited()) is None:
            if self.stop.wait(0.5):
                return
        if self.stop.wait(GROUP_STOP_S):  # Ctrl-C and supervisord signal the whole group
            return
        self.failure = f"the Rerun server (web viewer and data port) {_exit_code(code)}"
        log.error("%s: stopping the viewer (exit code 1)", self.failure)
        self.stop.set()

    def draw(self, kind: str, payload: bytes, key: str = "") -> None:
        """Decode and draw one ``kind`` of message received on ``key`` (by default the key that
        kind comes on). One that fails validation, or that the recorder will not draw (beyond
        its bounds), is counted under its key in :attr:`rejected`; one that fails to draw (our
        bug) is logged with its traceback and counted under ``draw``. Neither stops the view."""
        assert self.recorder is not None, "draw() before serve()"
        key = key or self.key_of[kind]
        expected = EXPECTED[kind]
        msg: Poses | Frames | EpisodeEnd | Status | None
        if expected is None:
            try:
                msg = decode_status(payload)
            except WireError as exc:
                self.rejected.count(key, exc)
                return
        else:
            msg = self.decode(key, payload, expected)
            if msg is None:
                return
        try:
            if isinstance(msg, Poses):
                self.recorder.on_poses(msg)
            elif isinstance(msg, Frames):
                self.recorder.on_frames(msg)
            elif isinstance(msg, EpisodeEnd):
                self.recorder.on_episode(msg)
            else:
                self.recorder.on_status(msg)
        except RefusedError as exc:
            self.rejected.count(key, exc)
            return
        except Exception as exc:  # a bug of ours: the view goes on without this message
            self.failures += 1
            if self.failures <= LOGGED_FAILURES or self.failures % 1000 == 0:
                log.error(
                    "failed to draw a %s message (%d failures so far):\n%s",
                    kind, self.failures, traceback.format_exc().rstrip(),
                )  # fmt: skip
            self.rejected.count("draw", f"{kind}: {exc!r}")
            return
        self.drawn += 1

    def status(self) -> ViewerStatus:
        return ViewerStatus(drawn=self.drawn, dropped=self.dropped, rejected=self.rejected.counts())

    def serve(self, max_seconds: float | None = None) -> Served:
        """Draw until SIGTERM, Ctrl-C, ``max_seconds`` or the Rerun server's exit; then flush
        the recording and stop the server. Status 0, 1 if the server exited on its own, 2 if
        its ports are taken."""
        vc = self.config.viewer
        if self.serve_web:
            busy = port_in_use(vc.host, vc.grpc_port, "grpc_port") or port_in_use(
                vc.host, vc.web_port, "web_port"
            )
            if busy:
                print(f"tfd viewer: {busy}", file=sys.stderr, flush=True)
                return Served(2)
            self.server = RerunServer(vc)
        try:
            return self._serve(max_seconds)
        finally:  # the server goes with the node, however it ends
            self.stop.set()  # from here on an exit of the server is ours
            if self.server is not None:
                self.server.stop()

    def _serve(self, max_seconds: float | None) -> Served:
        vc = self.config.viewer
        if self.server is not None:
            why = self.server.start(self.stop)
            if why is not None:
                print(f"tfd viewer: {why}", file=sys.stderr, flush=True)
                return Served(1)
            watcher = threading.Thread(target=self._watch, args=(self.server,), daemon=True)
            watcher.start()
        self.rec.set_sinks(*self._sinks())
        self.recorder = RerunDrawer(
            self.rec, self.config.world, vc.pose_hz, self.config.actor.actors
        )
        if self.server is not None:
            print(f"tfd viewer: open {vc.url}", flush=True)
        if self.save is not None:
            print(f"tfd viewer: recording to {self.save}", flush=True)
        self._deadline = None if max_seconds is None else time.monotonic() + max_seconds
        try:
            self.run()
        except SystemExit:  # stopped before the router was ever reached
            if self.failure is None:
                raise
        finally:  # the recording is flushed and the file completed, however the loop ended
            assert self.recorder is not None
            self.recorder.close()
            self.recorder = None
        log.info("viewer stopped: %d drawn, %d dropped", self.drawn, self.dropped)
        figures = {"drawn": self.drawn, "dropped": self.dropped}
        return Served(0 if self.failure is None else 1, figures)

    def declare(self, session: zenoh.Session, first: bool) -> list[object]:
        self._subs = [
            session.declare_subscriber(key, functools.partial(self._put, kind))
            for kind, key in self.key_of.items()
            if kind != "status"  # status replies come from polling
        ]
        return []

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        self._poller = threading.Thread(target=self._poll, args=(session,), daemon=True)
        self._poller.start()
        log.info("viewer of run %r drawing", self.config.run.name)
        while not self.stop.is_set():
            if self._deadline is not None and time.monotonic() >= self._deadline:
                break
            item = self.inbox.get(timeout_s=0.2)
            if item is not None:
                self.draw(*item)
        return Outcome.DONE

    def drain(self, session: zenoh.Session) -> Outcome:
        """Nothing new comes in; what is queued is still drawn, for :data:`DRAIN_S`."""
        self.stop.set()
        self._subs = []
        until = time.monotonic() + DRAIN_S
        while time.monotonic() < until and (item := self.inbox.get(timeout_s=0.0)):
            self.draw(*item)
        self.unsaid = len(self.inbox)
        if self._poller is not None:
            self._poller.join(timeout=self.config.viewer.poll_s + 1)
        return Outcome.DONE


def main(config: Config, save: Path | None, serve: bool, max_seconds: float | None) -> int:
    """``tfd viewer``: draw the run until SIGTERM or Ctrl-C."""
    node = ViewerNode(config, save, serve)
    node.handle_signals()
    return node.serve(max_seconds).status
