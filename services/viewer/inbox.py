"""The viewer's inbox: what the Zenoh callbacks hand to the drawing loop, never blocking them.

A callback only puts (a slow viewer drops messages and counts them; the actors publish poses and
frames fire-and-forget, so they never wait for it); one loop gets and draws. The lanes are taken
in order of what the view must not lose: episode ends and stats first (few, and the plots need
every one), then frames, then poses.
"""

from __future__ import annotations

import collections
import threading


class Inbox:
    """Three bounded queues, taken in order: episode ends and stats first, then frames, then
    poses. Beyond a bound (messages per queue, and :attr:`MAX_BYTES` of payloads in all) new
    messages are dropped and counted: under overload the view loses poses and images, not
    episode results. Items are ``(kind, payload, key)``.

    Example::

        inbox = Inbox(poses_max=2)
        inbox.put("poses", b"p", "tfd/run/telemetry/poses")     # from a Zenoh callback
        inbox.put("episode", b"e", "tfd/run/telemetry/episodes")
        inbox.get(timeout_s=0.2)  # ("episode", b"e", ...): episode ends go first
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
