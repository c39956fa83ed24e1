"""What ``tfd bench e2e`` measures in each of its layouts (one host, several hosts): the learner's
updates on batches sampled from a real replay against resident tensors, and a weights
publication until every actor reports it applied."""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import torch
import zenoh

from bench import harness
from bench.learner_bench import resident_batch
from common.bus import Prefetcher, ReplayClient, WeightsOut
from common.config import Config
from common.model import build_network, weights_to_bytes
from common.wire import ActorStatus, Keys, Weights, encode
from services.learner.update import Learner

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def learner_seconds(
    client: ReplayClient, config: Config, updates: int, filler: ReplayClient | None = None
) -> tuple[float, float]:
    """Seconds of ``updates`` updates on prefetched replay batches and on resident tensors,
    alternating one by one; the replay is first given real frames (through ``filler``, else
    ``client``)."""
    blobs = harness.compress_pairs(harness.render_frames(config, 2000), config.replay.codec)
    for chunk in harness.chunks(blobs, 100, actor=99):
        (filler or client).insert(chunk)
    lc = config.learner
    learner = Learner(lc)
    prefetch = Prefetcher(
        client.sample, lc.batch_size, lc.gamma, config.world.image_px, config.replay.codec,
        lc.prefetch_depth, lc.batches_per_request, nice=lc.prefetch_nice,
    )  # fmt: skip
    resident = resident_batch(lc.batch_size).to(learner.device)  # resident: on the device
    fed_s = bare_s = 0.0
    try:
        learner.update(prefetch.next(timeout_s=60))
        for _ in range(updates):
            t0 = time.perf_counter()
            learner.update(prefetch.next(timeout_s=60))
            t1 = time.perf_counter()
            learner.update(resident)
            fed_s += t1 - t0
            bare_s += time.perf_counter() - t1
    finally:
        prefetch.close()
    return fed_s, bare_s


POLL_S = 0.02  # between rounds of status asks (each goes through the router and the actor)
WEIGHTS_TRIALS = 5  # timed publications of a weights phase (tfd bench e2e --weights-trials)


class WeightsTimes(NamedTuple):
    """:func:`weights_applied`'s figures: ms from the put, per trial after the first."""

    first_ms: float  # the first publication, until every actor applied it
    applied_ms: list[float]  # until every actor applied it
    arrived_ms: list[float]  # until it had reached every actor (the network's share)
    sizes: dict[str, int]  # the payload's bytes, by the dtype the actors took


def weights_applied(
    s: zenoh.Session, keys: Keys, config: Config, actors: list[int], trials: int
) -> WeightsTimes:
    """Publish a full-size network ``1 + trials`` times as the learner does
    (:class:`~common.bus.WeightsOut`: float32, and bfloat16 for actors acting in bf16), with
    BLOCK so that no trial is lost; for each, the ms from the put until the last of ``actors``
    applied it (each actor's status says when, on its wall clock: this process shares that
    clock, on one machine or in its network namespaces). The first, put as soon as every
    actor is alive, is returned apart: it meets actors still starting (their first steps and
    inserts, the other actors' start-up), as a learner's first publication of a run does, and
    was the slowest in most runs (105-176 ms against 36-109 after). Also the payload's bytes
    by the dtype the actors took. Statuses are polled only to read that time, every
    :data:`POLL_S`, so their round trips are not counted and the polling loads the host
    little. Each status also says when the publication reached that actor, before it was
    decoded and loaded (``weights_arrived_at``), so each trial also gives the ms until the
    last actor had it."""
    for k in actors:
        harness.wait_alive(s, keys.alive("actor", k))
    out = WeightsOut(s, keys, zenoh.CongestionControl.BLOCK)
    _until_subscribed(s, keys, out, actors)
    net = build_network(config.learner.variant)
    tensors = {t: weights_to_bytes(net, dtype) for t, dtype in DTYPES.items()}
    ms, reached, took = [], [], {}
    for version in range(1, trials + 2):
        payloads = {t: encode(Weights(1000 + version, 0, config.learner.variant, data))
                    for t, data in tensors.items()}  # fmt: skip
        start = time.time()
        out.put(payloads["float32"], functools.partial(payloads.__getitem__, "bfloat16"))
        applied: dict[int, float] = {}
        arrived: dict[int, float] = {}
        while len(applied) < len(actors) and time.time() - start < 30:
            for k in set(actors) - set(applied):
                st = harness.query_status(s, keys.status("actor", k), ActorStatus)
                if st is not None and st.weights_version >= 1000 + version:
                    applied[k], arrived[k] = st.weights_applied_at, st.weights_arrived_at
                    took[_dtype(st)] = len(payloads[_dtype(st)])
            time.sleep(POLL_S)
        if len(applied) < len(actors):
            raise RuntimeError(
                f"actors {sorted(set(actors) - set(applied))} never applied v{1000 + version}"
            )
        ms.append(1000 * (max(applied.values()) - start))
        reached.append(1000 * (max(arrived.values()) - start))
        time.sleep(0.5)
    return WeightsTimes(ms[0], ms[1:], reached[1:], took)


def weights_text(applied_ms: list[float], arrived_ms: list[float]) -> str:
    """Each trial's ms until every actor applied it, and until it had reached every actor."""
    applied = ", ".join(f"{x:.0f}" for x in applied_ms)
    arrived = ", ".join(f"{x:.0f}" for x in arrived_ms)
    return f"{applied} ms (reached every actor after {arrived} ms: the network's share)"


def _dtype(status: ActorStatus) -> str:
    """The weights dtype an actor subscribes to, by its policy's precision."""
    return "bfloat16" if status.precision.startswith("bf16") else "float32"


def _until_subscribed(
    s: zenoh.Session, keys: Keys, out: WeightsOut, actors: list[int], timeout_s: float = 30
) -> None:
    """Return once the publisher matches the subscription of every dtype ``actors`` take: an
    actor's liveliness token can come before Zenoh matches its subscription, and a put until
    then would reach none of them (a learner's next publication would; a trial would wait
    for ever)."""
    deadline = time.monotonic() + timeout_s
    wanted: set[str] = set()
    for k in actors:
        while (st := harness.query_status(s, keys.status("actor", k), ActorStatus)) is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"actor {k} never answered a status query")
        wanted.add(_dtype(st))
    while not wanted <= out.subscribed():
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(wanted - out.subscribed()))
            raise RuntimeError(f"no subscriber of the {missing} weights matched in {timeout_s} s")
        time.sleep(POLL_S)


def describe_sizes(sizes: dict[str, int]) -> str:
    """``weights_applied``'s payload sizes, for a bench's text."""
    return ", ".join(f"{t} {n / 1e6:.1f} MB" for t, n in sorted(sizes.items()))
