"""``tfd viewer``: the run's telemetry from Zenoh, drawn live in Rerun's web viewer.

The node subscribes to the actors' poses, frames and episode ends and to the replay's stats, and
asks every service for its figures each ``viewer.poll_s``. Zenoh callbacks only enqueue (never
block: a slow viewer drops messages and counts them, and the actors publish poses and frames
fire-and-forget, so they never wait for it); one loop decodes and draws.

Rerun serves the data on ``viewer.grpc_port`` (bounded by ``viewer.memory_limit``; the oldest
data goes first) and its web viewer on ``viewer.web_port``; ``--save FILE.rrd`` also records
everything to a file.
"""

from __future__ import annotations

import collections
import functools
import logging
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from common.config import Config
from common.service import ServiceNode
from common.wire import EpisodeEnd, Frames, Poses, Status, ViewerStatus, decode, decode_status
from services.viewer.recorder import RunRecorder

log = logging.getLogger("tfd.viewer")
DRAIN_S = 5.0  # on stop, how long the queued messages are still drawn
LOGGED_REJECTIONS = 20  # then one line per thousand
DECODERS: dict[str, Callable[[bytes], Poses | Frames | EpisodeEnd | Status]] = {
    "poses": functools.partial(decode, expected=Poses),
    "frames": functools.partial(decode, expected=Frames),
    "episode": functools.partial(decode, expected=EpisodeEnd),
    "status": decode_status,  # any service's status, and the replay's stats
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


class Inbox:
    """What the Zenoh callbacks hand to the drawing loop, never blocking them.

    Three bounded queues, taken in order: episode ends and stats first (few, and the plots need
    every one), then frames, then poses. Beyond a bound new messages are dropped and counted:
    under overload the view loses poses and images, not episode results.
    """

    FRAMES_MAX = 64  # frames are the big messages (a few tens of KB each)

    def __init__(self, poses_max: int) -> None:
        self.limits = {"events": 100 * poses_max, "frames": self.FRAMES_MAX, "poses": poses_max}
        self.queues: dict[str, collections.deque[tuple[str, bytes]]] = {
            name: collections.deque() for name in self.limits
        }
        self.cond = threading.Condition()
        self.dropped = 0

    def put(self, kind: str, payload: bytes) -> None:
        lane = "poses" if kind == "poses" else "frames" if kind == "frames" else "events"
        with self.cond:
            if len(self.queues[lane]) >= self.limits[lane]:
                self.dropped += 1
                return
            self.queues[lane].append((kind, payload))
            self.cond.notify()

    def get(self, timeout_s: float) -> tuple[str, bytes] | None:
        with self.cond:
            if not any(self.queues.values()):
                self.cond.wait(timeout_s)
            for lane in self.queues.values():
                if lane:
                    return lane.popleft()
        return None

    def __len__(self) -> int:
        with self.cond:
            return sum(len(q) for q in self.queues.values())


class ViewerNode(ServiceNode):
    """Zenoh subscriptions feeding a :class:`RunRecorder` through an :class:`Inbox`."""

    def __init__(self, config: Config, save: Path | None = None, serve: bool = True) -> None:
        super().__init__(config, "viewer")
        self.save, self.serve_web = save, serve
        self.inbox = Inbox(config.viewer.queue_messages)
        self.drawn = self.rejected = self.unsaid = 0
        self.rec = rr.RecordingStream("tfdueling", recording_id=config.run.name)
        self.recorder: RunRecorder | None = None  # made once the sinks are set

    def _put(self, kind: str, sample: zenoh.Sample) -> None:
        self.inbox.put(kind, sample.payload.to_bytes())

    @property
    def dropped(self) -> int:
        return self.inbox.dropped + self.unsaid

    def _sinks(self) -> list[Any]:
        vc = self.config.viewer
        sinks: list[Any] = []
        if self.serve_web:
            # Rerun lets only pages from localhost read the data: allow the page it serves too
            local = vc.host in ("127.0.0.1", "localhost", "::1")
            origins = None if local else [f"http://{vc.host}:{vc.web_port}"]
            limit = vc.memory_limit
            server = rr.GrpcServerSink(
                vc.host, vc.grpc_port, server_memory_limit=limit, cors_allow_origin=origins
            )
            sinks.append(server)
        if self.save is not None:
            self.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save)))
        return sinks

    def _poll(self, session: zenoh.Session) -> None:
        """Every ``poll_s``: each service's status reply, for the learner and actor plots."""
        while not self.stop.wait(self.config.viewer.poll_s):
            replies = session.get(
                f"{self.keys.prefix}/status/**",
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.config.viewer.poll_s,
            )
            for reply in replies:
                if reply.ok is not None:
                    self._put("status", reply.ok)

    def draw(self, kind: str, payload: bytes) -> None:
        """Decode and draw one message; a bad one is counted and logged, never fatal."""
        assert self.recorder is not None, "draw() before serve()"
        try:
            msg = DECODERS[kind](payload)
            if isinstance(msg, Poses):
                self.recorder.on_poses(msg)
            elif isinstance(msg, Frames):
                self.recorder.on_frames(msg)
            elif isinstance(msg, EpisodeEnd):
                self.recorder.on_episode(msg)
            else:
                self.recorder.on_status(msg)
        except Exception as exc:  # a malformed or hostile message must not stop the view
            self.rejected += 1
            if self.rejected <= LOGGED_REJECTIONS or self.rejected % 1000 == 0:
                log.warning("ignored a %s message (%d so far): %s", kind, self.rejected, exc)
            return
        self.drawn += 1

    def status(self) -> ViewerStatus:
        return ViewerStatus(drawn=self.drawn, dropped=self.dropped, rejected=self.rejected)

    def serve(self, max_seconds: float | None = None) -> int:
        """Draw until SIGTERM, Ctrl-C or ``max_seconds``; then flush the recording."""
        vc = self.config.viewer
        if self.serve_web:
            busy = port_in_use(vc.host, vc.grpc_port, "grpc_port") or port_in_use(
                "0.0.0.0", vc.web_port, "web_port"
            )
            if busy:
                print(f"tfd viewer: {busy}", file=sys.stderr, flush=True)
                return 2
        self.rec.set_sinks(*self._sinks())
        self.recorder = RunRecorder(
            self.rec, self.config.world, vc.pose_hz, self.config.actor.actors
        )
        if self.serve_web:
            rr.serve_web_viewer(web_port=vc.web_port, open_browser=False, connect_to=vc.data_url)
            print(f"tfd viewer: open {vc.url}", flush=True)
        if self.save is not None:
            print(f"tfd viewer: recording to {self.save}", flush=True)
        deadline = None if max_seconds is None else time.monotonic() + max_seconds
        try:
            self._run(deadline)
        finally:  # the recording is flushed and the file completed, however the loop ended
            assert self.recorder is not None
            self.recorder.close()
            self.recorder = None
        log.info("viewer stopped: %d drawn, %d dropped", self.drawn, self.dropped)
        return 0

    def _run(self, deadline: float | None) -> None:
        with self.open_session() as session:
            subs = [
                session.declare_subscriber(key, functools.partial(self._put, kind))
                for key, kind in (
                    (self.keys.telemetry_poses, "poses"),
                    (self.keys.telemetry_frames, "frames"),
                    (self.keys.telemetry_episodes, "episode"),
                    (self.keys.stats, "status"),
                )
            ]
            self.announce(session)  # alive: subscribed
            poller = threading.Thread(target=self._poll, args=(session,), daemon=True)
            poller.start()
            log.info("viewer of run %r drawing", self.config.run.name)
            while not self.stop.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                item = self.inbox.get(timeout_s=0.2)
                if item is not None:
                    self.draw(*item)
            self.stop.set()
            del subs  # nothing new comes in; what is queued is still drawn, for a while
            until = time.monotonic() + DRAIN_S
            while time.monotonic() < until and (item := self.inbox.get(timeout_s=0.0)):
                self.draw(*item)
            self.unsaid = len(self.inbox)
            poller.join(timeout=self.config.viewer.poll_s + 1)


def main(config: Config, save: Path | None, serve: bool, max_seconds: float | None) -> int:
    """``tfd viewer``: draw the run until SIGTERM or Ctrl-C."""
    node = ViewerNode(config, save, serve)
    node.handle_signals()
    return node.serve(max_seconds)
