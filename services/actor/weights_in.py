"""An actor's side of the learner's weights.

Publications (``tfd/<run>/weights``, or ``weights/bf16`` where the policy acts in bf16) are
decoded and applied as they arrive, on a thread of their own (:meth:`WeightsIn.thread`) and
never during a forward: they load into the spare copy of the policy's
:class:`~services.actor.policy.SwappedNetwork`, and from a publication's arrival until it is
applied the step loop stands aside before each simulator call (:meth:`WeightsIn.give_way`).
The learner's ``weights/latest`` is asked at a session's start and on the schedule of
:class:`~services.actor.catchup.CatchUp`; which weights are taken is
:class:`~services.actor.weights_gate.WeightsGate`'s rule. Every payload is decoded through the
node's validating ``decode``; a refusal is counted under its key and the last good weights stay.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Protocol

import torch
import zenoh

from common.bus import ACROSS_HOSTS, WEIGHTS_PRIORITY
from common.model import QNetwork, load_weights, weights_to_bytes
from common.service import Rejections
from common.wire import LATEST_DTYPE, Keys, Weights, decode, encode
from services.actor.catchup import LATEST_TIMEOUT_S, CatchUp
from services.actor.policy import SwappedNetwork
from services.actor.weights_gate import WeightsGate

log = logging.getLogger("tfd.actor")
POLL_S = 0.1
# A publication's load waits at most this long for the step loop to give way (a load alone
# is a few milliseconds); past it the two share the GIL.
GIVE_WAY_S = 0.5


class WeightsCounters(Protocol):
    """The figures of an actor's status that its weights set."""

    weights_version: int
    weights_applied_at: float
    weights_arrived_at: float
    learner_restarts: int


class Decode(Protocol):
    def __call__(self, key: object, payload: bytes, expected: type[Weights]) -> Weights | None: ...


class WeightsIn:
    """The weights an actor acts with, and how they reach it (the module doc)."""

    def __init__(
        self,
        nets: SwappedNetwork,
        bf16: bool,
        variant: str,
        keys: Keys,
        counters: WeightsCounters,
        rejected: Rejections,
        decode: Decode,
    ) -> None:
        self.nets, self.variant, self.keys = nets, variant, keys
        self._bf16 = bf16
        self.key = keys.weights_bf16 if bf16 else keys.weights  # publications it subscribes to
        self.counters, self.rejected, self.decode = counters, rejected, decode
        self.gate = WeightsGate(variant)  # which publications it takes
        self.catchup = CatchUp()  # when it asks weights/latest
        self._applying = threading.RLock()  # the weights thread or the step loop (latest)
        self._learner_back = threading.Event()  # a learner's token appeared: ask its weights
        # cleared from a publication's arrival until it is applied: the step loop gives way
        self._no_load = threading.Event()
        self._no_load.set()
        # publications for the weights thread; one that arrives stops the step loop at its
        # next render until it is applied
        self.inbox = Newest(self._no_load.clear)
        self._latest: zenoh.handlers.Handler[zenoh.Reply] | None = None  # the ask in flight

    @property
    def net(self) -> QNetwork:
        """The policy's network now (of :attr:`nets`)."""
        return self.nets.current

    def session_opened(self) -> None:
        """A new session: an ask of the one before never answers."""
        self._latest = None

    def on_weights(
        self, msg: Weights, key: str = "weights", arrived_at: float | None = None
    ) -> None:
        """Apply ``msg`` if :attr:`gate` takes it (services/actor/weights_gate.py) and its
        payload loads (names, shapes, dtype, finite values: common.model.load_weights);
        a refusal is counted in ``rejected`` under ``key``, the last good weights kept."""
        with self._applying:  # the weights thread and the step loop (weights/latest) both apply
            self._apply(msg, key, time.time() if arrived_at is None else arrived_at)

    def _apply(self, msg: Weights, key: str, arrived_at: float) -> None:
        held = self.counters.weights_version
        verdict = self.gate.judge(held, msg.version, msg.incarnation, msg.variant)
        if verdict.refusal is not None:
            self.rejected.count(key, verdict.refusal)
        if not verdict.take:
            return
        try:
            self._load(msg.tensors)
        except ValueError as exc:
            self.rejected.count(key, f"weights v{msg.version}: {exc}")
            return
        if verdict.learner_restarted:
            log.info(
                "took weights v%d of a new learner (incarnation %d) over v%d",
                msg.version, msg.incarnation, held,
            )  # fmt: skip
            self.counters.learner_restarts += 1
        self.gate.taken(msg.incarnation)
        self.counters.weights_version = msg.version
        self.counters.weights_applied_at = time.time()
        self.counters.weights_arrived_at = arrived_at
        self.catchup.applied(time.monotonic())

    def fetch_at_start(self, session: zenoh.Session, reopened: bool = False) -> None:
        """Ask the learner for its newest weights (``weights/latest``) and wait for them, when
        a session opens, before the first steps (the schedule: services/actor/catchup.py)."""
        if not self.catchup.asks_at_start(time.monotonic(), reopened):
            return
        took = False
        for reply in self.ask(session):
            took = self.take_reply(reply) or took
        if not took:
            self.catchup.start_unanswered(reopened)

    def ask(self, session: zenoh.Session) -> zenoh.handlers.Handler[zenoh.Reply]:
        self.catchup.asked(time.monotonic())
        key = self.keys.weights_latest  # a bf16 policy asks for half the bytes
        selector = f"{key}?{LATEST_DTYPE}=bf16" if self._bf16 else key
        return session.get(
            selector, timeout=LATEST_TIMEOUT_S, congestion_control=ACROSS_HOSTS,
            priority=WEIGHTS_PRIORITY,
        )  # fmt: skip

    def take_reply(self, reply: zenoh.Reply) -> bool:
        """Apply the weights of a ``weights/latest`` reply; True if it held weights."""
        if reply.ok is None:
            return False
        key = self.keys.weights_latest
        took = self.take(key, reply.ok.payload.to_bytes(), key)
        if took:  # applied, or old news: the learner's newest is held either way
            self.catchup.answered(time.monotonic())
        return took

    def take(
        self, received_on: object, payload: bytes, key: str = "weights",
        arrived_at: float | None = None,
    ) -> bool:  # fmt: skip
        """Decode ``payload`` (received on ``received_on``, at ``arrived_at``: now if not
        given) as weights and apply them (a refusal counted under ``key``); True if it held
        weights (applied, or old news), False if it did not decode."""
        arrived_at = time.time() if arrived_at is None else arrived_at
        msg = self.decode(received_on, payload, Weights)
        if msg is not None:
            self.on_weights(msg, key, arrived_at)
        return msg is not None

    def on_learner_token(self, sample: zenoh.Sample) -> None:
        """A learner's liveliness token appeared (Zenoh's thread): the actor's Zenoh session
        reaches a learner again, after a partition healed (a client drops every token it saw
        when its link goes, and is told them again once it is back) or a learner's restart."""
        if sample.kind == zenoh.SampleKind.PUT:
            self.catchup.learner_token(time.monotonic())
            self._learner_back.set()

    def refresh(self, session: zenoh.Session, outage: bool) -> None:
        """From the step loop, never waiting: ask ``weights/latest`` when the schedule
        (:attr:`catchup`) says so, and take the reply of the ask in flight when it has come."""
        now = time.monotonic()
        back = self._learner_back.is_set()
        self._learner_back.clear()
        trigger = self.catchup.trigger(now, outage, back)
        if trigger.learner_back:
            log.info("a learner is in view: asking for its newest weights")
        if self._latest is not None:
            self._poll(self._latest, now)
        plan = self.catchup.plan(now, trigger, self._latest is not None)
        if plan.drop:
            self._latest = None  # it went before the link came back: ask anew
        if plan.ask:
            self._latest = self.ask(session)

    def _poll(self, replies: zenoh.handlers.Handler[zenoh.Reply], now: float) -> None:
        """The ask in flight: its weights taken, or its end or timeout with none (a try)."""
        try:
            reply, ended = replies.try_recv(), False
        except zenoh.ZError:  # "empty and closed": the query is over, no weights came
            reply, ended = None, True
        if reply is not None and self.take_reply(reply):
            self.catchup.reply_taken(now, self.counters.weights_version)
            self._latest = None
        elif ended or self.catchup.timed_out(now):
            self._latest = None
            self.catchup.reply_missing(now, ended)

    @contextlib.contextmanager
    def thread(self) -> Iterator[None]:
        """The weights thread (:meth:`_run`) taking from :attr:`inbox` while the block runs;
        started before the step loop lowers its own priority, which threads inherit."""
        done = threading.Event()
        taker = threading.Thread(target=self._run, args=(done,), name="weights", daemon=True)
        taker.start()
        try:
            yield
        finally:
            done.set()
            taker.join(timeout=5)

    def _run(self, done: threading.Event) -> None:
        """The weights thread: each publication is decoded and applied as it arrives, not at
        the step loop's next turn (a step of K simulators is tens of milliseconds), and at
        the process's own priority, above the step loop's (``actor.step_nice``); the forward
        waits for the load, never the other way round."""
        try:
            self.rehearse()
        except Exception:  # a rehearsal only: publications are taken all the same
            log.exception("rehearsing a weights load failed")
        while not done.is_set():
            taken = self.inbox.take(POLL_S)
            if taken is None:
                continue
            sample, arrived_at = taken
            self._no_load.clear()  # (the put did) the step loop waits at its next render
            try:
                self.take(sample.key_expr, sample.payload.to_bytes(), arrived_at=arrived_at)
            except Exception:  # a bug here must not end the thread: the loop asks as well
                log.exception("applying a weights publication failed")
            finally:
                self._no_load.set()

    def rehearse(self) -> None:
        """The weights thread, first: decode a publication of the policy's own weights, in the
        dtype this actor subscribes to, and load it into each copy of :attr:`nets` (the values
        the policy acts with unchanged, nothing counted). A thread's first decode and first
        load into each copy pay for what later ones reuse (its allocator's first buffers of a
        payload's size, torch's first calls); paid here, no publication waits for them."""
        dtype = torch.bfloat16 if self._bf16 else torch.float32
        with self._applying:  # not between a weights/latest reply and the copy it went into
            payload = encode(Weights(0, 0, self.variant,
                                     weights_to_bytes(self.nets.current, dtype)))  # fmt: skip
            for _ in range(2):  # each load fills the spare copy, which then is the current one
                self._load(decode(payload, Weights).tensors)

    def _load(self, tensors: bytes) -> None:
        """Load safetensors bytes into the spare copy of :attr:`nets`, which then acts
        (:func:`~common.model.load_weights`: ``ValueError`` and nothing changed if refused)."""
        self.nets.load(functools.partial(load_weights, data=tensors, bf16=self._bf16))

    def give_way(self) -> None:
        """The step loop, before each simulator step in this process and before each of its
        camera renders (``MultiRobotEnv.give_way``): from the moment a publication
        arrives until the weights thread has applied it, wait (at most :data:`GIVE_WAY_S`).
        PyBullet keeps the GIL for the whole of each call, and every call into torch the load
        makes gives the GIL up and must win it back; standing aside, the loop lets the load
        run alone."""
        if not self._no_load.is_set() and not self._no_load.wait(GIVE_WAY_S):
            self._no_load.set()  # a load this long (or a lost one) need not stop every render


class Newest:
    """The newest sample a subscriber delivered: :meth:`put` on Zenoh's thread (a publication
    not yet taken is replaced, as weights supersede each other), :meth:`take` on one other.
    ``arrived`` is called at each put, before the taker wakes."""

    def __init__(self, arrived: Callable[[], None] = lambda: None) -> None:
        self._sample: tuple[zenoh.Sample, float] | None = None
        self._lock = threading.Lock()
        self._arrived = threading.Event()
        self._on_put = arrived

    def put(self, sample: zenoh.Sample) -> None:
        self._on_put()
        with self._lock:
            self._sample = sample, time.time()
            self._arrived.set()

    def take(self, timeout_s: float) -> tuple[zenoh.Sample, float] | None:
        """The newest sample and when it was put (``time.time()``), waiting up to
        ``timeout_s`` for one; None if none came."""
        if not self._arrived.wait(timeout_s):
            return None
        with self._lock:
            taken, self._sample = self._sample, None
            self._arrived.clear()
        return taken
