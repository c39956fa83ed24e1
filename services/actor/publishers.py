"""An actor's telemetry for the viewer, over Zenoh: one
:class:`~services.actor.telemetry.TelemetrySink` per simulator (the viewer draws each as an
arena of its own), drawn through the open session's publishers.

Poses and frames may be dropped under congestion (a later one replaces them); episode ends never
are (the viewer's scores count them). Frames go at most once per ``actor.image_period_s``
(:class:`Every`). The sinks outlive a session: each new session's publishers take over.
"""

from __future__ import annotations

import math
import time

import zenoh

from common.wire import EpisodeEnd, Frames, Keys, Poses, encode
from services.actor.telemetry import TelemetrySink
from services.actor.vector import Rollouts


class TelemetryPublishers:
    """The actor's telemetry as a :class:`~services.actor.telemetry.TelemetryReceiver` over
    Zenoh (the module doc says what may be dropped)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
        self.poses = session.declare_publisher(keys.telemetry_poses, congestion_control=drop)
        self.frames = session.declare_publisher(keys.telemetry_frames, congestion_control=drop)
        self.episodes = session.declare_publisher(keys.telemetry_episodes, congestion_control=block)

    def on_poses(self, msg: Poses) -> None:
        self.poses.put(encode(msg))

    def on_frames(self, msg: Frames) -> None:
        self.frames.put(encode(msg))

    def on_episode(self, msg: EpisodeEnd) -> None:
        self.episodes.put(encode(msg))


class Every:
    """True at most once per ``period_s`` of the monotonic clock (never when it is <= 0)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last = -math.inf

    def __call__(self, env_steps: int) -> bool:
        now = time.monotonic()
        if self.period_s <= 0 or now - self._last < self.period_s:
            return False
        self._last = now
        return True


class Telemetry:
    """The telemetry sinks of actor ``actor``'s rollouts, frames every ``image_period_s``."""

    def __init__(self, rollouts: Rollouts, actor: int, image_period_s: float) -> None:
        self.rollouts, self.actor, self.image_period_s = rollouts, actor, image_period_s
        self.sinks: list[TelemetrySink] = []

    def publish_to(self, publishers: TelemetryPublishers) -> None:
        """Draw through ``publishers`` (a new session's) from now on; the first time, put a
        sink on each rollout."""
        if not self.sinks:
            self.sinks = [
                TelemetrySink(r.env, self.actor, publishers, Every(self.image_period_s), k)
                for k, r in enumerate(self.rollouts.rollouts)
            ]
            for r, sink in zip(self.rollouts.rollouts, self.sinks, strict=True):
                r.sinks.append(sink)
        for sink in self.sinks:
            sink.recorder = publishers

    def remove(self) -> None:
        """Take the sinks off the rollouts (the last session's stop)."""
        for r, sink in zip(self.rollouts.rollouts, self.sinks, strict=True):
            r.sinks.remove(sink)
