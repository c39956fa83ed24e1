"""The replay's bounded queues and the worker thread behind each.

Zenoh runs a callback on the thread that reads the link, so a callback that waits (for the GIL,
the replay's lock, the rate limiter) stalls everything else arriving on it. The replay's
callbacks therefore only :meth:`Jobs.offer` the request to a queue of at most
``replay.queue_limit``; a full queue is the caller's to answer (the node counts and refuses it),
so a peer can never make the replay hold more than that. One thread per queue hands the
requests, in order, to their handler until the stop; a handler that raises is logged and the
next request handled: a handler bug does not take the service down.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

log = logging.getLogger("tfd.replay")
POLL_S = 0.1  # a worker looks at the stop at least this often
T = TypeVar("T")


class Jobs(Generic[T]):
    """A bounded queue of one kind of request and the thread that handles them.

    Example::

        inserts = Jobs(64, node.on_insert, node.stop)
        inserts.start()
        if not inserts.offer(query):   # from Zenoh's callback
            ...                        # full: answer "sent again"
    """

    def __init__(self, limit: int, handle: Callable[[T], None], stop: threading.Event) -> None:
        self.handle = handle
        self.stop = stop
        self._queue: queue.Queue[T] = queue.Queue(limit)
        self._thread: threading.Thread | None = None

    def offer(self, item: T) -> bool:
        """Queue ``item`` (any thread, never waits); False when the queue is full."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            return False
        return True

    def start(self) -> None:
        """Start the worker thread; it runs until :attr:`stop` is set."""
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def join(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds for the worker to end (after the stop)."""
        if self._thread is not None:
            self._thread.join(timeout=timeout)

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                item = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                self.handle(item)
            except Exception:  # a handler bug must not take the service down
                log.exception("handler failed")
