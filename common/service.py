"""The process shell every service node shares: its Zenoh session, its status and its stop.

A node (the replay, the learner, an actor, the viewer) keeps its algorithm in pure modules and
subclasses :class:`ServiceNode` for the rest, so the shell is written once:

- one Zenoh session from ``[network]`` (:func:`common.bus.session_config`);
- a queryable on ``status/<service>/<id>`` answering :meth:`ServiceNode.status`, a typed
  message of :mod:`common.wire`, for ``tfd status``, the viewer and the tests;
- a liveliness token on ``alive/<service>/<id>``, declared by :meth:`ServiceNode.announce`
  once the node's own endpoints are declared: a token seen means the node is listening;
- a stop flag, :attr:`ServiceNode.stop`, set by SIGTERM and Ctrl-C (:meth:`handle_signals`) or
  by :meth:`request_stop`; the node's ``serve`` loop ends on it and then saves what it must.
"""

from __future__ import annotations

import abc
import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType

import zenoh

from common.bus import session_config
from common.config import Config
from common.wire import Keys, Status, encode


class ServiceNode(abc.ABC):
    """The shell of one service process: subclasses give :meth:`status` and a ``serve`` method.

    Example::

        class ViewerNode(ServiceNode):
            def __init__(self, config: Config) -> None:
                super().__init__(config, "viewer")
                self.drawn = 0

            def status(self) -> ViewerStatus:
                return ViewerStatus(self.drawn, 0, 0)

            def serve(self) -> None:
                with self.open_session() as session:   # status answered from here on
                    sub = session.declare_subscriber(self.keys.telemetry_poses, self.on_poses)
                    self.announce(session)             # alive: subscribed
                    while not self.stop.wait(0.1):
                        ...

        node = ViewerNode(config)
        node.handle_signals()  # SIGTERM and Ctrl-C end serve()
        node.serve()
    """

    def __init__(self, config: Config, service: str, ident: int = 0) -> None:
        self.config = config
        self.keys = Keys(config.run.name)
        self.service = service
        self.ident = ident
        self.stop = threading.Event()
        self._token: zenoh.LivelinessToken | None = None

    @abc.abstractmethod
    def status(self) -> Status:
        """The node's figures now (called on Zenoh's threads: take the node's lock if needed)."""

    def reply_status(self, query: zenoh.Query) -> None:
        """Answer a status query with :meth:`status`."""
        with query:
            query.reply(query.key_expr, encode(self.status()))

    @contextlib.contextmanager
    def open_session(
        self, on_status: Callable[[zenoh.Query], None] | None = None
    ) -> Iterator[zenoh.Session]:
        """The node's Zenoh session, answering status queries with ``on_status`` (by default
        :meth:`reply_status` on Zenoh's thread; a node whose callbacks only enqueue passes its
        queue's ``put``). The token and the status queryable go when the block ends."""
        with zenoh.open(session_config(self.config.network)) as session:
            key = self.keys.status(self.service, self.ident)
            status_q = session.declare_queryable(key, on_status or self.reply_status)
            try:
                yield session
            finally:
                self._token = None  # a dropped token is undeclared
                del status_q  # closed with the session

    def announce(self, session: zenoh.Session) -> None:
        """Declare the liveliness token ``alive/<service>/<id>``: call it once the node's
        endpoints are declared, so that whoever sees the token can use them."""
        self._token = session.liveliness().declare_token(self.keys.alive(self.service, self.ident))

    def request_stop(self, signum: int = 0, frame: FrameType | None = None) -> None:
        """Set :attr:`stop` (also the signal handler)."""
        self.stop.set()

    def handle_signals(self) -> None:
        """Make SIGTERM and SIGINT (Ctrl-C) call :meth:`request_stop`; from the main thread."""
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
