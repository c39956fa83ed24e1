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

The node's parts: :mod:`services.viewer.inbox` (the bounded queues between the callbacks and the
loop), :mod:`services.viewer.recorder` (the drawing) and :mod:`services.viewer.server` (the Rerun
CLI child).
"""

from __future__ import annotations

import functools
import logging
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from common.bus import ask_status
from common.config import Config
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
from services.viewer.inbox import Inbox
from services.viewer.recorder import RefusedError, RerunDrawer
from services.viewer.server import RerunServer

log = logging.getLogger("tfd.viewer")
DRAIN_S = 5.0  # on stop, how long the queued messages are still drawn
LOGGED_FAILURES = 5  # draw failures logged with their traceback; then one in a thousand
# what each kind of inbox message decodes as (None: any service's status)
EXPECTED: dict[str, type[Poses | Frames | EpisodeEnd | ReplayStatus] | None] = {
    "poses": Poses,
    "frames": Frames,
    "episode": EpisodeEnd,
    "stats": ReplayStatus,  # the replay's stats, published
    "status": None,  # a status reply, from any service
}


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
        why = server.watch(self.stop)
        if why is None:
            return
        self.failure = why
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
            self.recorder.draw(msg)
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
        if self.serve_web:
            server = RerunServer(self.config.viewer)
            busy = server.busy()
            if busy:
                print(f"tfd viewer: {busy}", file=sys.stderr, flush=True)
                return Served(2)
            self.server = server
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
