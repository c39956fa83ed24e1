"""When a stream is idle: the replay closes a stream that has had no chunk for ``idle_s``.

A stream is an actor's robot in one incarnation (``(actor, incarnation, robot)``); while open,
the store holds its last frames for the next chunk's context. An actor that stopped or was
killed never says so, so its streams are closed once idle for ``replay.stream_idle_s`` and their
frames freed (the stored transitions stay; a later chunk opens the stream again). Finding the
idle ones walks every stream under the replay's lock, so it is done at most once per
``min(CHECK_S, idle_s / 2)``. Pure: the caller passes the time.

Example::

    streams = IdleStreams(idle_s=10.0, open_keys=[], now=0.0)
    streams.seen((1, inc, 0), now=0.0)   # a chunk of actor 1's robot 0
    streams.due(now=11.0)                # True: time to look
    streams.idle(now=11.0)               # [(1, inc, 0)]: close it (it is forgotten here)
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable

CHECK_S = 1.0


class IdleStreams:
    """The time each open stream last had a chunk."""

    def __init__(self, idle_s: float, open_keys: Iterable[Hashable], now: float) -> None:
        self.idle_s = idle_s
        self._seen = dict.fromkeys(open_keys, now)
        self._checked = -math.inf

    def seen(self, key: Hashable, now: float) -> None:
        """A chunk of stream ``key`` was stored at ``now``."""
        self._seen[key] = now

    def due(self, now: float) -> bool:
        """Whether to look for idle streams at ``now`` (if so, the next look is counted from
        ``now``)."""
        if now - self._checked < min(CHECK_S, self.idle_s / 2):
            return False
        self._checked = now
        return True

    def idle(self, now: float) -> list[Hashable]:
        """The streams without a chunk for over ``idle_s``, forgotten here: close them."""
        idle = [k for k, seen in self._seen.items() if now - seen > self.idle_s]
        for key in idle:
            del self._seen[key]
        return idle
