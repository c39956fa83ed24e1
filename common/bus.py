"""Zenoh plumbing shared by the services' nodes: session configuration, the replay client
(acknowledged inserts, sample queries, priority updates, status) and the learner's prefetcher.

Zenoh is imported only where a session is opened or configured: the service nodes, this
module, :mod:`common.service` and :mod:`common.auth`, and the commands and benches that open a
session of their own (``tfd up``, ``tfd status``, ``tfd join``, the benches that start
services). Example::

    with zenoh.open(session_config(config.network)) as session:
        replay = ReplayClient(session, Keys(config.run.name), timeout_s=10)
        ack = replay.insert(chunk)              # blocks while the replay holds the ack back
        sample = replay.sample(32)              # compressed frames + index arrays
"""

from __future__ import annotations

import ipaddress
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import zenoh

from common.auth import authenticates, check_credentials, role_file
from common.batch import Batch, split, to_batch
from common.codec import Codec
from common.config import ConfigError, NetworkConfig
from common.cpu import lower_priority, nice_now
from common.wire import (
    Ack,
    Chunk,
    ErrorReply,
    Keys,
    M,
    Priorities,
    ReplayStatus,
    Sample,
    SampleRequest,
    Throttled,
    WireError,
    encode,
)
from common.wire import decode as decode_message

ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"  # where the router listens, and the services look for it
SECURE_PROTOCOLS = ("tls", "quic")
OPEN_TIMEOUT_MS = 3000  # one attempt to open a link (TCP, TLS and Zenoh's handshake)
CONNECT_RETRY = {"period_init_ms": 500, "period_max_ms": 2000, "period_increase_factor": 2}
REOPEN_AFTER_TIMEOUTS = 3  # timeouts without a reply of the replay's own: reopen the session
# Requests that reach across hosts go with DROP, and so do their replies (Zenoh gives a reply
# its query's QoS). A router pushes a BLOCK message into a link's full queue by waiting, on the
# thread that reads the sender's link: one cut-off host whose queue filled would stall all the
# sender says to everyone (the replay's acks to a cut-off actor held back its samples to the
# learner, and a status query to it held back the asker's other queries). A dropped request
# is one unanswered: the actor sends it again, a status poll asks again.
ACROSS_HOSTS = zenoh.CongestionControl.DROP
# Status queries, and so their replies, go ahead of experience: an actor draining its buffer
# after a heal keeps its DATA queue full of inserts, and a status reply (DROP) behind them was
# lost, for the whole drain
STATUS_PRIORITY = zenoh.Priority.INTERACTIVE_LOW
# The weights (publications, and weights/latest asks and so their replies) go behind the
# rest: 6 MB of fragments filled the DATA queue towards an actor, and an ack behind them
# (DROP) was lost; the actor then waited out the insert's timeout
WEIGHTS_PRIORITY = zenoh.Priority.DATA_LOW
# A request that ends unanswered before this share of its timeout was ended by Zenoh: no
# queryable matched it, or the one that did went away (the replay stopping), and says so
EARLY_END = 0.9
log = logging.getLogger("tfd.network")


def ask_status(
    session: zenoh.Session, key: str, timeout_s: float
) -> zenoh.handlers.Handler[zenoh.Reply]:
    """The status replies of every service matching ``key`` (``status/**``, ``status/actor/3``):
    every replier's, unconsolidated, asked with :data:`ACROSS_HOSTS` at
    :data:`STATUS_PRIORITY`."""
    return session.get(
        key,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
        congestion_control=ACROSS_HOSTS,
        priority=STATUS_PRIORITY,
    )


def _endpoints(value: str) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()]


def _file_endpoints(conf: zenoh.Config, key: str, mode: str) -> list[str]:
    """The endpoints a Zenoh file gives for ``key`` (a list, or a map by mode)."""
    value = json.loads(conf.get_json(f"{key}/endpoints"))
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(e) for e in value] if isinstance(value, list) else []


def exposed(endpoint: str) -> bool:
    """Whether a listening ``endpoint`` (``proto/host:port``) is reachable from other hosts:
    anything but a loopback address, ``localhost`` or a Unix socket."""
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return False
    host = address.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return False
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it resolves to whatever the network says
        return True


def _check_exposure(conf: zenoh.Config, listen: list[str], net: NetworkConfig) -> None:
    """Refuse a listening endpoint beyond loopback without TLS and authentication, unless
    ``network.insecure``; then warn, naming it."""
    for endpoint in filter(exposed, listen):
        secure = endpoint.split("/", 1)[0] in SECURE_PROTOCOLS and authenticates(conf)
        if secure:
            continue
        if net.insecure:
            log.warning(
                "listening on %s without TLS and authentication (network.insecure): anyone "
                "who reaches this port can read and write the run",
                endpoint,
            )
            continue
        key = "network.listen"
        raise ConfigError(
            f"{key}: {endpoint} listens beyond loopback without TLS and authentication; write "
            "credentials with `tfd auth init DIR --host NAME` and set network.auth_dir = DIR "
            "(a tls/ endpoint), listen on 127.0.0.1, or accept an open port with --insecure "
            "(network.insecure = true)",
            key,
        )


def session_config(net: NetworkConfig, role: str = "observer") -> zenoh.Config:
    """A Zenoh configuration for a session of ``role`` (one of :data:`common.auth.ROLES`) from
    the ``[network]`` section.

    It starts from ``network.zenoh_config``, else from the role's file in ``network.auth_dir``
    (TLS, user/password, the router's access control), else from Zenoh's defaults; mode,
    endpoints and scouting are then written over it. Closed by default: the router listens on
    :data:`ROUTER_ENDPOINT`, a client listens nowhere, a peer only on ``network.listen``;
    multicast scouting and gossip are off (every session reaches the others through the
    router, whose access control then holds for all); shared memory is off (Zenoh's same-host
    shared-memory transport has a race that drops replies under CPU load).

    Raises:
        ConfigError: an unreadable file, a placeholder password, or a listening endpoint beyond
            loopback without TLS and authentication (unless ``network.insecure``).
    """
    source = net.zenoh_config or (str(role_file(net.auth_dir, role)) if net.auth_dir else "")
    conf = zenoh.Config()
    if source:
        key = "network.zenoh_config" if net.zenoh_config else "network.auth_dir"
        try:
            conf = zenoh.Config.from_file(source)
        except Exception as exc:  # zenoh raises its own ZError for syntax and unknown keys
            raise ConfigError(f"{key}: {source} is not a usable Zenoh config: {exc}", key) from exc
        check_credentials(conf, source)
    mode = "router" if role == "router" else net.mode

    def from_file(key: str) -> list[str]:  # Zenoh's own defaults are not a file's
        return _file_endpoints(conf, key, mode) if source else []

    connect = _endpoints(net.connect) or from_file("connect")
    if role == "router":  # the one router of a run connects to nothing
        listen = _endpoints(net.listen) or from_file("listen")
        listen, connect = listen or [ROUTER_ENDPOINT], []
    else:  # a router's file read by the services next to it never makes them listen there
        connect = connect or [ROUTER_ENDPOINT]
        listen = _endpoints(net.listen) if mode == "peer" else []
    _check_exposure(conf, listen, net)
    if mode == "client":  # open() waits this long for the router (it may be starting too)
        conf.insert_json5("connect/timeout_ms", json.dumps(int(1000 * net.timeout_s)))
    if role != "router":  # back soon after a cut: a try made while the link was down gives up
        # in OPEN_TIMEOUT_MS (Zenoh's default 10 s held reconnects ~10 s past a heal)
        conf.insert_json5("transport/unicast/open_timeout", json.dumps(OPEN_TIMEOUT_MS))
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(net.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


class WeightsOut:
    """Where a learner puts its weights: float32 on ``weights``, and bfloat16 on
    ``weights/bf16`` for the actors whose forward runs under bf16 autocast (they act exactly as
    on float32 weights, :func:`common.model.load_weights`, from half the bytes). Each is
    encoded and put only while a subscriber matches its key, so a run whose actors all act in
    one precision pays for one."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        congestion_control: zenoh.CongestionControl = ACROSS_HOSTS,
    ) -> None:
        self._float32, self._bf16 = (
            session.declare_publisher(
                key, congestion_control=congestion_control, priority=WEIGHTS_PRIORITY
            )
            for key in (keys.weights, keys.weights_bf16)
        )

    def put(self, float32: bytes, bf16: Callable[[], bytes]) -> None:
        """Put ``float32`` (an encoded :class:`~common.wire.Weights`), and ``bf16()`` (the same
        in bfloat16), each where it is subscribed to; the smaller goes first."""
        if _matched(self._bf16):
            self._bf16.put(bf16())
        if _matched(self._float32):
            self._float32.put(float32)

    def subscribed(self) -> set[str]:
        """The dtypes (``"float32"``, ``"bfloat16"``) a subscriber matches now: a put reaches no
        actor whose subscription Zenoh has not matched yet (that can trail the actor's
        liveliness token), which takes the next publication or ``weights/latest``."""
        pubs = (("float32", self._float32), ("bfloat16", self._bf16))
        return {dtype for dtype, pub in pubs if _matched(pub)}


def _matched(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``pub`` (Zenoh's stubs type ``matching_status`` as a bool;
    it is a ``MatchingStatus``)."""
    status: Any = pub.matching_status
    return bool(status.matching)


class ReplayError(RuntimeError):
    """The replay answered with an error (``reason``: its :class:`~common.wire.ErrorReply`'s), or
    (``timed_out``) did not answer in time."""

    def __init__(self, message: str, timed_out: bool = False, reason: str = "") -> None:
        super().__init__(message)
        self.timed_out = timed_out
        self.reason = reason


class ThrottledError(ReplayError):
    """The replay held an insert back (nothing stored): send it again after ``retry_after_s``.
    Back-pressure, not an outage; ``reason`` is the :class:`~common.wire.Throttled` reply's
    ("disk": the replay's disk is full)."""

    def __init__(self, message: str, retry_after_s: float, reason: str = "rate") -> None:
        super().__init__(message, reason=reason)
        self.retry_after_s = retry_after_s


class ReplayClient:
    """Requests to the replay service of one run.

    Replies are checked: one that fails to decode (or an ack that names another chunk) is
    skipped and reported to ``on_bad_reply(key, error)``, and the next is read; a request whose
    replies were all bad counts as unanswered (the actor sends it again: the replay's duplicate
    filter makes that safe), never as a refusal."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        timeout_s: float = 10.0,
        on_bad_reply: Callable[[str, Exception], None] | None = None,
        droppable: bool = False,
    ) -> None:
        self.session = session
        # ``droppable`` (an actor's inserts): ACROSS_HOSTS at DATA, a dropped request being one
        # unanswered that the actor sends again. The others' (the learner's samples) block, at
        # DATA_LOW, so that an actor's ack never waits in the replay's queue behind a sample
        # reply of hundreds of kB; inserts above DATA would starve the actor's status replies
        self.congestion_control = ACROSS_HOSTS if droppable else zenoh.CongestionControl.BLOCK
        self.priority = zenoh.Priority.DATA if droppable else zenoh.Priority.DATA_LOW
        self.keys = keys
        self.timeout_s = timeout_s
        self.on_bad_reply = on_bad_reply or (lambda key, exc: None)
        self.answered_at = time.monotonic()  # the last reply of the replay's own (or creation)
        self._pending = zenoh.CancellationToken()  # of the request in flight
        self._priorities = session.declare_publisher(
            keys.priorities, congestion_control=zenoh.CongestionControl.BLOCK
        )

    def _request(
        self,
        key: str,
        payload: bytes,
        expected: type[M],
        timeout_s: float | None,
        check: Callable[[M], None] | None = None,
    ) -> M:
        timeout = timeout_s or self.timeout_s
        self._pending = pending = zenoh.CancellationToken()
        asked = time.monotonic()
        replies = self.session.get(
            key,
            payload=payload,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
            congestion_control=self.congestion_control,
            priority=self.priority,
            cancellation_token=pending,
        )
        bad = 0
        for reply in replies:
            try:
                if reply.ok is not None:
                    msg = decode_message(reply.ok.payload.to_bytes(), expected)
                    self.answered_at = time.monotonic()
                    if check is not None:
                        check(msg)
                    return msg
                if reply.err is not None:
                    self._raise_error(key, reply.err.payload.to_bytes(), timeout)
            except WireError as exc:
                bad += 1
                self.on_bad_reply(key, exc)
        said = f" ({bad} bad replies skipped)" if bad else ""
        if pending.is_cancelled:
            raise ReplayError(f"{key}: no reply yet, and the request was interrupted{said}", True)
        took = time.monotonic() - asked
        if took < EARLY_END * timeout:  # Zenoh ended it: the queryable went, or none matched
            raise ReplayError(
                f"{key}: no reply; the request ended after {took:.1f} s of its {timeout:g} "
                f"(no replay answering){said}", True,
            )  # fmt: skip
        raise ReplayError(f"{key}: no reply within {timeout:g} s{said}", True)

    def _raise_error(self, key: str, raw: bytes, timeout: float) -> None:
        """Raise what an error reply says; WireError when it is neither the replay's nor Zenoh's
        (a timeout's text)."""
        try:
            held = decode_message(raw, Throttled)
        except WireError:
            pass
        else:
            self.answered_at = time.monotonic()
            wait = held.retry_after_ms / 1000
            why = " (the replay's disk is full)" if held.reason == "disk" else ""
            raise ThrottledError(
                f"{key}: throttled{why}, retry after {wait:g} s", wait, held.reason
            )
        try:
            err = decode_message(raw, ErrorReply)
        except WireError as exc:
            if exc.reason != "malformed":  # msgpack of the wrong kind: not Zenoh's text
                raise
            text = raw.decode(errors="replace")[:200]
            raise ReplayError(f"{key}: no reply within {timeout:g} s ({text})", True) from None
        self.answered_at = time.monotonic()
        unanswered = err.reason in ("timeout", "busy")  # nothing wrong with the request: ask again
        raise ReplayError(
            f"{key}: rejected ({err.reason}: {err.message})", unanswered, reason=err.reason
        )

    def interrupt(self) -> None:
        """End the request in flight now, as unanswered (an insert is then sent again): once
        the replay is seen back after a partition, a request sent into the cut need not wait
        out its timeout. Any thread."""
        self._pending.cancel()  # type: ignore[no-untyped-call]  # the stub names no return type

    def silent_s(self) -> float | None:
        """Seconds since the replay's own last reply through this client (or its creation) if
        that is :data:`REOPEN_AFTER_TIMEOUTS` x ``timeout_s`` or more, else None: what a
        session the router no longer routes to looks like, and a node then reopens it
        (docs/operations.md)."""
        silent = time.monotonic() - self.answered_at
        return silent if silent >= REOPEN_AFTER_TIMEOUTS * self.timeout_s else None

    def insert(self, chunk: Chunk, timeout_s: float | None = None) -> Ack:
        def same_chunk(ack: Ack) -> None:
            if (ack.actor, ack.seq) != (chunk.actor, chunk.seq):
                raise WireError(
                    "field", f"ack of actor {ack.actor} chunk {ack.seq}, not {chunk.seq}"
                )

        return self._request(self.keys.insert, encode(chunk), Ack, timeout_s, same_chunk)

    def sample(
        self, batch: int, timeout_s: float | None = None, weights_version: int = -1
    ) -> Sample:
        """``batch`` rows; ``weights_version`` is the asking learner's (the replay measures how
        fresh arriving experience is against it)."""
        timeout_ms = int(1000 * (timeout_s or self.timeout_s))
        request = encode(SampleRequest(batch, timeout_ms, weights_version))
        return self._request(self.keys.sample, request, Sample, timeout_s)

    def status(self, timeout_s: float | None = None) -> ReplayStatus:
        return self._request(self.keys.status("replay"), b"", ReplayStatus, timeout_s)

    def update_priorities(
        self, ids: npt.NDArray[np.int64], td_error: npt.NDArray[np.float32]
    ) -> None:
        msg = Priorities(ids.astype(np.int64), np.abs(td_error).astype(np.float32))
        self._priorities.put(encode(msg))


class Prefetcher:
    """Keeps ``depth`` sample queries in flight, each for ``batches_per_request`` mini-batches,
    and decodes replies into tensors on its own threads, so the training loop only takes ready
    batches: ``batch = prefetcher.next()``. The threads run ``nice`` below the creating thread
    (``learner.prefetch_nice``): on a busy host they take what the update leaves of the cores,
    and pause the update's threads less.

    A reply the replay holds back (a timeout) is asked again. A bad one is skipped and the
    thread fetches on: an error reply of the replay, a sample that fails to decode or holds a
    frame that does not decompress; it is counted in :attr:`bad_samples` and passed to
    ``on_bad`` (on the prefetch thread). After either, the thread waits :attr:`RETRY_S` before
    it asks again, so a replay that is absent or answers every query at once with an error or
    garbage is not asked in a busy loop. Any other error is raised by :meth:`next`."""

    RETRY_S = 0.1

    def __init__(
        self,
        fetch: Callable[[int], Sample],
        batch: int,
        gamma: float,
        px: int,
        codec: Codec,
        depth: int = 2,
        batches_per_request: int = 1,
        on_bad: Callable[[Exception], None] | None = None,
        nice: int = 0,
    ) -> None:
        self._fetch = fetch
        self._nice = (nice_now(), nice)  # the threads' own: this thread's + nice (common.cpu)
        self._batch, self._per_request = batch, batches_per_request
        self._gamma, self._px, self._codec = gamma, px, codec
        self._on_bad = on_bad or (lambda exc: None)
        self._lock = threading.Lock()
        self._bad_samples = 0
        self._ready: queue.Queue[Batch | BaseException] = queue.Queue(
            maxsize=depth * batches_per_request
        )
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._run, name=f"prefetch-{k}", daemon=True)
            for k in range(depth)
        ]
        for t in self._threads:
            t.start()

    @property
    def bad_samples(self) -> int:
        """Sample replies skipped so far (see the class docstring)."""
        with self._lock:
            return self._bad_samples

    def _skip(self, exc: Exception) -> None:
        with self._lock:
            self._bad_samples += 1
        try:
            self._on_bad(exc)
        except Exception:  # the caller's callback must not end the thread
            log.exception("the prefetcher's on_bad callback failed")

    def _run(self) -> None:
        lower_priority(*self._nice, "a prefetch thread")
        while not self._stop.is_set():
            items: list[Batch | BaseException]
            try:
                sample = self._fetch(self._batch * self._per_request)
                items = list(
                    split(to_batch(sample, self._gamma, self._px, self._codec), self._batch)
                )
            except (ReplayError, ValueError) as exc:
                # ValueError: WireError, CodecError (a corrupt frame) and to_batch's own; a
                # ReplayError that timed out is the replay holding samples back, not a bad one
                if not (isinstance(exc, ReplayError) and exc.timed_out):
                    self._skip(exc)
                self._stop.wait(self.RETRY_S)
                continue
            except Exception as exc:  # anything else: surface it, keep the thread alive
                items = [exc]
            for item in items:
                while not self._stop.is_set():
                    try:
                        self._ready.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue

    def next(self, timeout_s: float | None = None) -> Batch:
        item = self._ready.get(timeout=timeout_s)
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
