"""Zenoh plumbing shared by the services' nodes: session configuration, the replay client
(acknowledged inserts, sample queries, priority updates, status) and the learner's prefetcher.

Only node modules and this one import zenoh. Example::

    with zenoh.open(session_config(config.network)) as session:
        replay = ReplayClient(session, Keys(config.run.name), timeout_s=10)
        ack = replay.insert(chunk)              # blocks while the replay holds the ack back
        sample = replay.sample(32)              # compressed frames + index arrays
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import zenoh

from common.batch import Batch, split, to_batch
from common.codec import Codec
from common.config import ConfigError, NetworkConfig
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


def session_config(net: NetworkConfig) -> zenoh.Config:
    """A Zenoh configuration from the ``[network]`` section (multicast scouting off by default;
    shared memory off: Zenoh's same-host shared-memory transport has a race that drops replies
    under CPU load), starting from ``network.zenoh_config`` when one is given (TLS,
    authentication, access control)."""
    conf = zenoh.Config()
    if net.zenoh_config:
        try:
            conf = zenoh.Config.from_file(net.zenoh_config)
        except Exception as exc:  # zenoh raises its own ZError for syntax and unknown keys
            key = "network.zenoh_config"
            raise ConfigError(
                f"{key}: {net.zenoh_config} is not a usable Zenoh config: {exc}", key
            ) from exc
    conf.insert_json5("mode", json.dumps(net.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(net.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    # With a file, the endpoints are always written over it (empty when unset): a router's file
    # read by the services next to it must not make them listen on the router's endpoint.
    for key, value in (("connect", net.connect), ("listen", net.listen)):
        endpoints = [e.strip() for e in value.split(",") if e.strip()]
        if endpoints or net.zenoh_config:
            conf.insert_json5(f"{key}/endpoints", json.dumps(endpoints))
    return conf


class ReplayError(RuntimeError):
    """The replay answered with an error (``reason``: its :class:`~common.wire.ErrorReply`'s), or
    (``timed_out``) did not answer in time."""

    def __init__(self, message: str, timed_out: bool = False, reason: str = "") -> None:
        super().__init__(message)
        self.timed_out = timed_out
        self.reason = reason


class ThrottledError(ReplayError):
    """The replay's rate limiter held an insert back (nothing stored): send it again after
    ``retry_after_s``. Back-pressure, not an outage."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class ReplayClient:
    """Requests to the replay service of one run."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout_s: float = 10.0) -> None:
        self.session = session
        self.keys = keys
        self.timeout_s = timeout_s
        self._priorities = session.declare_publisher(
            keys.priorities, congestion_control=zenoh.CongestionControl.BLOCK
        )

    def _request(self, key: str, payload: bytes, expected: type[M], timeout_s: float | None) -> M:
        replies = self.session.get(
            key,
            payload=payload,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s or self.timeout_s,
        )
        for reply in replies:
            if reply.ok is not None:
                try:
                    return decode_message(reply.ok.payload.to_bytes(), expected)
                except WireError as exc:
                    raise ReplayError(f"{key}: bad reply ({exc})") from exc
            if reply.err is not None:
                raw = reply.err.payload.to_bytes()
                try:
                    held = decode_message(raw, Throttled)
                except WireError:
                    pass
                else:
                    wait = held.retry_after_ms / 1000
                    raise ThrottledError(f"{key}: throttled, retry after {wait:g} s", wait)
                try:
                    err = decode_message(raw, ErrorReply)
                except WireError:  # not the replay's: Zenoh's own, a timeout
                    text = raw.decode(errors="replace")
                    raise ReplayError(
                        f"{key}: no reply within {timeout_s or self.timeout_s:g} s ({text})", True
                    ) from None
                raise ReplayError(
                    f"{key}: rejected ({err.reason}: {err.message})", reason=err.reason
                )
        raise ReplayError(f"{key}: no reply within {timeout_s or self.timeout_s:g} s", True)

    def insert(self, chunk: Chunk, timeout_s: float | None = None) -> Ack:
        return self._request(self.keys.insert, encode(chunk), Ack, timeout_s)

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
    batches: ``batch = prefetcher.next()``."""

    def __init__(
        self,
        fetch: Callable[[int], Sample],
        batch: int,
        gamma: float,
        px: int,
        codec: Codec,
        depth: int = 2,
        batches_per_request: int = 1,
    ) -> None:
        self._fetch = fetch
        self._batch, self._per_request = batch, batches_per_request
        self._gamma, self._px, self._codec = gamma, px, codec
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

    def _run(self) -> None:
        while not self._stop.is_set():
            items: list[Batch | BaseException]
            try:
                sample = self._fetch(self._batch * self._per_request)
                items = list(
                    split(to_batch(sample, self._gamma, self._px, self._codec), self._batch)
                )
            except ReplayError as exc:
                if exc.timed_out:  # the replay holds samples back (too small, or rate limit)
                    continue
                items = [exc]
            except Exception as exc:  # e.g. a corrupt frame: surface it, keep the thread alive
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
