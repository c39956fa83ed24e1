"""The learner's weights, on a Zenoh session and a thread of their own.

A publication of megabytes sent with congestion control DROP is lost whole when a queue on
its way stays full for a moment (a loaded host, a link that just came back), so weights go
with BLOCK: publications on ``weights``, and the replies on ``weights/latest`` (Zenoh gives a
reply its query's congestion control, and actors ask with BLOCK). But a router pushes a BLOCK
message into a full queue by waiting, on the thread that reads the sender's link: with one
cut-off host it would hold back everything else that link carries, until Zenoh closes the
cut-off host's link (``block.wait_before_close``, 5 s). On a session of their own the weights
are all it holds back: the learner's samples, priorities and status go on through the node's
session, and its training never waits for a put, which is made on this module's thread.
"""

from __future__ import annotations

import logging
import threading

import zenoh

from common.wire import Keys

log = logging.getLogger("tfd.learner")
JOIN_S = 5.0  # at close, how long the putting thread may take to finish a put


class WeightsServer:
    """Puts the newest weights handed to :meth:`publish` and answers ``weights/latest`` with
    them. A publication not yet put when a newer one comes is replaced (newest only)."""

    def __init__(self, session: zenoh.Session, keys: Keys, latest: bytes) -> None:
        self._key = keys.weights_latest
        self._latest = latest
        self._pending: bytes | None = None
        self._closed = False
        self._cond = threading.Condition()
        self._pub = session.declare_publisher(
            keys.weights, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._queryable = session.declare_queryable(self._key, self._on_latest)
        self._thread = threading.Thread(target=self._run, name="weights", daemon=True)
        self._thread.start()

    def publish(self, payload: bytes) -> None:
        """Hand the newest weights over: put on ``weights`` soon, from now on the answer to
        ``weights/latest``; never waits for the network."""
        with self._cond:
            self._latest = self._pending = payload
            self._cond.notify()

    def close(self) -> None:
        """Stop the thread (after the put in progress, if any) and undeclare."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=JOIN_S)
        self._queryable.undeclare()  # type: ignore[no-untyped-call]  # the stub names no type
        self._pub.undeclare()  # type: ignore[no-untyped-call]

    def _on_latest(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self._key, self._latest)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                payload, self._pending = self._pending, None
            try:
                self._pub.put(payload)
            except zenoh.ZError as exc:  # the session closing under it: the next one puts
                log.warning("weights not published: %s", exc)
