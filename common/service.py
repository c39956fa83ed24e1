"""The process shell every service node shares: its Zenoh session, its status and its stop.

A node (the replay, the learner, an actor, the viewer) keeps its algorithm in pure modules and
subclasses :class:`ServiceNode` for the rest, so the shell is written once:

- one Zenoh session from ``[network]`` (:func:`common.bus.session_config`);
- a queryable on ``status/<service>/<id>`` answering :meth:`ServiceNode.status`, a typed
  message of :mod:`common.wire`, for ``tfd status``, the viewer and the tests, from a thread of
  its own: Zenoh runs a callback on the thread that reads the link, so a callback that waits
  (for the GIL, a lock, a full send queue) stalls everything else arriving on it;
- a liveliness token on ``alive/<service>/<id>``, declared by :meth:`ServiceNode.announce`
  once the node's own endpoints are declared: a token seen means the node is listening;
- :attr:`ServiceNode.rejected`: every payload a peer sends is decoded through :meth:`decode`,
  which counts one that fails validation per key (``rejected`` in the node's status), logs it
  rate-limited and goes on: nothing a peer sends ends a process;
- a stop flag, :attr:`ServiceNode.stop`, set by SIGTERM and Ctrl-C (:meth:`handle_signals`) or
  by :meth:`request_stop`; the node's ``serve`` loop ends on it and then saves what it must;
- one lifecycle, :meth:`ServiceNode.run`: open a session, declare the node's endpoints,
  announce, serve; a session that went silent or is half there (:attr:`Outcome.REOPEN`) is
  closed and a new one opened, the node's state going on; once served, drain (in the last
  session) and stop. Every node's run ends in one :class:`Served`.
- :func:`refuse_second`: the replay and the learner refuse to start while another process of
  the run holds their token (one run, one set of services).
"""

from __future__ import annotations

import abc
import collections
import contextlib
import dataclasses
import enum
import json
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import zenoh

from common.bus import session_config
from common.config import Config
from common.wire import MAX_COUNTED_KEYS, Keys, M, Status, WireError, decode, encode

CONNECT_RETRY_S = 1.0
STATUS_QUERIES_HELD = 8  # status queries waiting for the replying thread; older ones go
MAX_KEY_CHARS = 200
OTHER_KEYS = "(other keys)"
LOG_EVERY_S = 60.0
CLOSE_RETRY_S = 5.0  # close_session: how long a refused close is tried again
SOLE_CONNECT_S = 1.0  # claim_sole: how long it waits for a router or peer to ask
SOLE_WAIT_S = 12.0  # ... and how long a token must stay to be another live process's (a lease)


class SoleServiceError(RuntimeError):
    """Another live process already serves this run as this service (its token is held)."""


def source_address(endpoints: list[str]) -> str:
    """The local address this host reaches the first of ``endpoints`` from (what the router
    sees), or ``""`` when it cannot be told (no endpoint, a name that does not resolve)."""
    for endpoint in endpoints:
        address = endpoint.partition("/")[2].split("#", 1)[0]
        host, _, port = address.rpartition(":")
        try:
            family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.connect((host.strip("[]"), int(port)))  # UDP: nothing is sent
                return str(probe.getsockname()[0])
        except (OSError, ValueError):
            continue
    return ""


class Rejections:
    """Payloads refused from peers, counted per key (below the run's prefix): the first of each
    key is logged at once, later ones in a summary at most every :data:`LOG_EVERY_S`.
    Thread-safe (Zenoh callbacks count too)."""

    def __init__(self, log: logging.Logger, prefix: str) -> None:
        self._log, self._prefix = log, prefix + "/"
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()
        self._unlogged = 0
        self._last_log = 0.0

    def count(self, key: str, why: Exception | str) -> None:
        key = key.removeprefix(self._prefix)[:MAX_KEY_CHARS]
        now = time.monotonic()
        with self._lock:
            if key not in self._counts and len(self._counts) >= MAX_COUNTED_KEYS - 1:
                key = OTHER_KEYS  # a peer's wildcard queries could name keys without end
            first = key not in self._counts
            self._counts[key] += 1
            self._unlogged += 0 if first else 1
            summary = self._unlogged and now - self._last_log >= LOG_EVERY_S
            if first or summary:
                self._last_log = now
            unlogged, total = self._unlogged, dict(self._counts)
            if summary:
                self._unlogged = 0
        if first:
            self._log.warning("refused a message on %s: %s (further ones are counted)", key, why)
        elif summary:
            self._log.warning("refused %d more messages; by key so far: %s", unlogged, total)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class Outcome(enum.Enum):
    """How one session of a node's :meth:`ServiceNode.run` ended."""

    DONE = "done"  # stopped (asked to, or the work is done): drain, then stop
    REOPEN = "reopen"  # silent or half there: close it and open a new one


@dataclass(frozen=True)
class Served:
    """What a node's run ends in: its exit status (0: stopped as asked) and its final
    figures (printed as JSON by ``tfd actor``, counted by the tests)."""

    status: int = 0
    figures: dict[str, Any] = field(default_factory=dict)


def close_session(session: zenoh.Session, retry_s: float = CLOSE_RETRY_S) -> None:
    """Close ``session``. While a call of another thread's on it is under way, Zenoh's Python
    binding refuses ("Already borrowed": seen once, as an actor reopened its session just
    after its router's host came back), so this tries again every 10 ms for ``retry_s``."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            session.close()  # type: ignore[no-untyped-call]  # the stub names no return type
            return
        except RuntimeError as exc:
            if "borrowed" not in str(exc) or time.monotonic() >= deadline:
                raise
            time.sleep(0.01)


def refuse_second(config: Config, service: str, ident: int = 0) -> None:
    """Refuse to be a second one of ``service`` in the run (the replay, the learner), before
    anything is read or built: if ``alive/<service>/<id>`` is held, and stays held for
    :data:`SOLE_WAIT_S` (a killed process's token can linger until its lease ends), raise
    :class:`SoleServiceError`. Without a router or peer within :data:`SOLE_CONNECT_S` there is
    nobody to ask, and nothing is refused.

    Raises:
        SoleServiceError: another process holds the token; the message names the key.
    """
    key = Keys(config.run.name).alive(service, ident)
    try:
        session = zenoh.open(session_config(config.network, service))
    except zenoh.ZError:
        return  # no router yet: the service's own start waits for it
    try:
        info = session.info
        deadline = time.monotonic() + SOLE_CONNECT_S
        while not (list(info.routers_zid()) or list(info.peers_zid())):
            if time.monotonic() >= deadline:
                return
            time.sleep(0.05)
        held_until = time.monotonic() + SOLE_WAIT_S
        while any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
            if time.monotonic() >= held_until:
                raise SoleServiceError(
                    f"another {service} of run {config.run.name!r} is alive (it holds {key}): "
                    f"a run has one {service}; stop that one first"
                )
            time.sleep(1.0)
    finally:
        close_session(session)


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

    def __init__(
        self, config: Config, service: str, ident: int = 0, stop: threading.Event | None = None
    ) -> None:
        self.config = config
        self.keys = Keys(config.run.name)
        self.service = service
        self.ident = ident
        self.stop = stop or threading.Event()  # given: one that signals already set
        self.rejected = Rejections(logging.getLogger(f"tfd.{service}"), self.keys.prefix)
        self.host = socket.gethostname()
        self.address = ""  # known once connected: the address it reaches the router from
        self._token: zenoh.LivelinessToken | None = None
        self.sessions_reopened = 0  # sessions closed and opened anew by run()

    def decode(self, key: object, payload: bytes, expected: type[M]) -> M | None:
        """``payload`` from a peer, received on ``key``, as an ``expected`` message; ``None``
        (counted in :attr:`rejected`, logged rate-limited) if it fails validation."""
        try:
            return decode(payload, expected)
        except WireError as exc:
            self.rejected.count(str(key), exc)
            return None

    # ------------------------------------------------------------- the lifecycle
    def run(self) -> Served:
        """Open a session, :meth:`declare`, announce, :meth:`serve_session`; on
        :attr:`Outcome.REOPEN` close it (counted in :attr:`sessions_reopened`) and open a new
        one; on :attr:`Outcome.DONE` :meth:`drain` in the same session (which may still ask for
        a reopen); then :meth:`stopped`. :meth:`running` wraps it all."""
        first = True
        with self.running():
            while True:
                with self.open_session(self.status_handler()) as session:
                    held = self.declare(session, first)
                    self.announce(session)
                    outcome = self.serve_session(session, first)
                    if outcome is Outcome.DONE:
                        outcome = self.drain(session)
                    self.session_ended(session)
                    del held  # undeclared before the session closes
                first = False
                if outcome is Outcome.DONE:
                    break
                self.sessions_reopened += 1
        return self.stopped()

    def running(self) -> AbstractContextManager[None]:
        """What lives across every session of :meth:`run` (a thread, say); none by default."""
        return contextlib.nullcontext()

    def status_handler(self) -> Callable[[zenoh.Query], None] | None:
        """How status queries are answered (:meth:`open_session`'s ``on_status``)."""
        return None

    def declare(self, session: zenoh.Session, first: bool) -> list[object]:
        """Declare the node's endpoints on ``session`` (the first one, or a reopened one);
        returns what must be held until the session ends."""
        return []

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        """The node's work in one session, after its token is announced."""
        raise NotImplementedError(f"{type(self).__name__} runs no sessions of its own")

    def drain(self, session: zenoh.Session) -> Outcome:
        """After the work, in the session still open: deliver or save what must be."""
        return Outcome.DONE

    def session_ended(self, session: zenoh.Session) -> None:
        """A session's work and drain are over; it closes next (nothing to do by default)."""
        return

    def stopped(self) -> Served:
        """After the last session: close what the node holds; its final status and figures."""
        return Served()

    @abc.abstractmethod
    def status(self) -> Status:
        """The node's figures now (called on Zenoh's threads: take the node's lock if needed)."""

    def _reply_statuses(
        self, queries: zenoh.Queryable[zenoh.handlers.Handler[zenoh.Query]]
    ) -> None:
        """Answer status queries until the session closes; a failure to answer is logged (the
        first, then every 100th) and the next query answered."""
        failed = 0
        for query in queries:
            try:
                self.reply_status(query)
            except Exception:
                failed += 1
                if failed == 1 or failed % 100 == 0:
                    logging.getLogger(f"tfd.{self.service}").exception(
                        "status reply failed (%d so far)", failed
                    )

    def reply_status(self, query: zenoh.Query) -> None:
        """Answer a status query with :meth:`status`, with this host's name and address."""
        msg = dataclasses.replace(self.status(), host=self.host, address=self.address)
        with query:  # on its own key, not the query's (a wildcard): the ACL allows only that
            query.reply(self.keys.status(self.service, self.ident), encode(msg))

    @contextlib.contextmanager
    def open_session(
        self, on_status: Callable[[zenoh.Query], None] | None = None
    ) -> Iterator[zenoh.Session]:
        """The node's Zenoh session, answering status queries with ``on_status`` (called on
        Zenoh's thread: a node whose callbacks only enqueue passes its queue's ``put``), by
        default with :meth:`reply_status` on a thread of its own. The token and the status
        queryable go when the block ends."""
        session = self._connect()
        with contextlib.ExitStack() as closing:
            closing.callback(close_session, session)
            key = self.keys.status(self.service, self.ident)
            status_q: object  # the queryable: undeclared when the session closes
            if on_status is not None:
                status_q = session.declare_queryable(key, on_status)
            else:
                queries = session.declare_queryable(
                    key, zenoh.handlers.RingChannel(STATUS_QUERIES_HELD)
                )
                threading.Thread(
                    target=self._reply_statuses, args=(queries,), name="status", daemon=True
                ).start()
                status_q = queries
            try:
                yield session
            finally:
                self._token = None  # a dropped token is undeclared
                del status_q

    def _connect(self) -> zenoh.Session:
        """Open the session; while the router cannot be reached (not started yet, restarting),
        try again every :data:`CONNECT_RETRY_S` until :attr:`stop`, saying so once a minute."""
        conf = session_config(self.config.network, self.service)
        last_log = -LOG_EVERY_S
        while True:
            try:
                session = zenoh.open(conf)
                self.address = source_address(json.loads(conf.get_json("connect/endpoints")))
                return session
            except zenoh.ZError as exc:
                if self.stop.is_set():
                    raise SystemExit(0) from exc  # stopped before it ever connected
                if time.monotonic() - last_log >= LOG_EVERY_S:
                    last_log = time.monotonic()
                    logging.getLogger(f"tfd.{self.service}").warning(
                        "cannot connect (%s); retrying every %g s", exc, CONNECT_RETRY_S
                    )
                self.stop.wait(CONNECT_RETRY_S)

    def announce(self, session: zenoh.Session) -> None:
        """Declare the liveliness token ``alive/<service>/<id>``: call it once the node's
        endpoints are declared, so that whoever sees the token can use them."""
        self._token = session.liveliness().declare_token(self.keys.alive(self.service, self.ident))

    def request_stop(self, signum: int = 0, frame: FrameType | None = None) -> None:
        """Set :attr:`stop` (also the signal handler)."""
        self.stop.set()

    @staticmethod
    def stop_on_signals() -> threading.Event:
        """An event SIGTERM and SIGINT set, for a node's ``stop`` (from the main thread): a
        signal that comes while the node is still starting (building networks, timing
        precisions) stops it cleanly as soon as it serves."""
        stop = threading.Event()
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, lambda *_: stop.set())
        return stop

    def handle_signals(self) -> None:
        """Make SIGTERM and SIGINT (Ctrl-C) call :meth:`request_stop`; from the main thread."""
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
