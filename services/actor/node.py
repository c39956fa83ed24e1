"""The actor service: its simulators, its copy of the network, experience to the replay.

The actor's node wires its parts onto the Zenoh session through
:meth:`~common.service.ServiceNode.run`: the step loop steps what
:mod:`services.actor.stepping` builds (the simulators, the policy, the rollouts, epsilon at the
run's global step, which the replay's stats set), cuts each robot's steps into chunks
(:mod:`services.actor.chunker`) and hands them to the delivery (:mod:`services.actor.delivery`:
the outbox, its spool and sender); new weights come through :mod:`services.actor.weights_in`, on
a thread of their own and never during a forward; telemetry goes out through
:mod:`services.actor.publishers`; a session found stuck or half there
(:mod:`services.actor.session_watch`) is reopened. Its status and final figures are
:mod:`services.actor.status`'s. Every payload from a peer is decoded through
:meth:`~common.service.ServiceNode.decode`; a bad one is counted (``rejected``) and refused.

One process per actor id (:mod:`services.actor.claim`; ``--id auto``:
:mod:`services.actor.slots`): before it touches its spool or steps, the actor looks for the id's
liveliness token; if another process holds it, the actor exits with status 2
(:class:`~services.actor.claim.ActorIdTakenError`). Two started at the same moment both pass
that check; the replay then refuses the second one's chunks (``incarnation``) and it exits the
same way.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
import time
from contextlib import AbstractContextManager

import zenoh

from common.bus import ReplayClient, ReplayError
from common.config import Config
from common.cpu import lower_priority, nice_now
from common.model import QNetwork
from common.run_record import RunPaths, new_incarnation
from common.service import Outcome, Served, ServiceNode
from common.wire import Ack, ActorStatus, Chunk, ReplayStatus
from services.actor.claim import ActorIdTakenError, check_id_free
from services.actor.delivery import Delivery
from services.actor.outbox import Outbox
from services.actor.publishers import Telemetry, TelemetryPublishers
from services.actor.session_watch import SessionWatch
from services.actor.slots import claimed_id
from services.actor.status import ActorCounters, Report
from services.actor.stepping import Stepping
from services.actor.weights_in import WeightsIn

log = logging.getLogger("tfd.actor")
# The actor process's GIL switch interval (Python's default is 5 ms): a thread that wants the
# GIL asks the holder to let go after this long, so Zenoh's callbacks and the weights thread
# wait less behind the step loop, which keeps the GIL for whole simulator calls.
SWITCH_INTERVAL_S = 0.0005


class ActorNode(ServiceNode):
    """One actor: simulator, policy copy, outbox and its sender; :attr:`stop` ends the step
    loop."""

    def __init__(self, config: Config, actor_id: int, stop: threading.Event | None = None) -> None:
        super().__init__(config, "actor", actor_id, stop)
        self.incarnation = new_incarnation()  # names this process's chunks, and sends them
        self.stepping = Stepping(config, actor_id, self.incarnation, self._enqueue)
        s = self.stepping
        self.sims, self.envs, self.policy, self.chunks = s.sims, s.envs, s.policy, s.chunks
        self.precision, self.compiled, self.rollout = s.precision, s.compiled, s.rollout
        self.delivery: Delivery | None = None  # opened in the first session
        self.counters = ActorCounters()
        self.weights = WeightsIn(  # publications load into the spare copy of the pair
            s.nets, self.precision.precision == "bf16", config.learner.variant, self.keys,
            self.counters, self.rejected, self.decode,
        )  # fmt: skip
        s.give_way_to(self.weights.give_way)  # before each simulator step and each render
        self.watch = SessionWatch(config.network.timeout_s)  # when it reopens a session
        self.half_open = self.watch.half_open
        self.telemetry = Telemetry(self.rollout, actor_id, config.actor.image_period_s)
        self.report = Report(
            actor_id, self.incarnation, self.counters, s, RunPaths.of(config.run).dir
        )
        self._session: zenoh.Session | None = None  # of the loop now, for _idle's asks
        self._stats_sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        self.max_env_steps: int | None = None  # serve()'s
        self._replay: ReplayClient | None = None  # of the session open now
        self._nice = nice_now()  # the step loop's goes actor.step_nice above it (common.cpu)
        self._started = time.monotonic()

    def _on_replay_token(self, sample: zenoh.Sample) -> None:
        """The replay's token appeared (Zenoh's thread): the insert in flight, sent perhaps
        into a cut that has healed, is sent again now rather than at its timeout. When it last
        appeared is told to :attr:`half_open`."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self.half_open.replay_token(time.monotonic())
        replay = self._replay
        if replay is not None:
            if self.outbox is not None and self.outbox.state == "outage":
                log.info("the replay is in view again: sending the chunk in flight again now")
            replay.interrupt()

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        """A transport of the actor's Zenoh session opens (Zenoh's thread): every one but the
        session's first is a reconnect, and :attr:`half_open` waits for the tokens a reconnect
        brings."""
        if event.kind == zenoh.SampleKind.PUT:
            self.half_open.transport_opened(time.monotonic())

    def _on_stats(self) -> None:
        """The replay's latest stats, if new ones came: the run's global step from them."""
        sample = self._stats_sub.try_recv() if self._stats_sub is not None else None
        if sample is not None:
            msg = self.decode(sample.key_expr, sample.payload.to_bytes(), ReplayStatus)
            if msg is not None:
                self.stepping.run_steps.on_replay_inserted(
                    msg.inserted, self.rollout.counters.env_steps
                )

    # ----------------------------------------------------------------- sending
    def _enqueue(self, chunk: Chunk) -> None:
        assert self.outbox is not None, "chunks are made only while serving"
        version = self.counters.weights_version
        self.outbox.put(
            dataclasses.replace(chunk, weights_version=version), self.stop, idle=self._idle
        )

    def _idle(self) -> None:
        """While the step loop waits for the replay (back-pressure, or a drain after an
        outage): new weights are still taken, published or asked for."""
        if self._session is not None:
            self.weights.refresh(self._session, self._in_outage())

    def _in_outage(self) -> bool:
        return self.outbox is not None and self.outbox.state == "outage"

    def _insert(self, chunk: Chunk) -> Ack:
        """The outbox's insert: through the session open now. One caught by the session's
        close (a reopen) is unanswered: the outbox sends it again."""
        assert self._replay is not None, "chunks are sent only while serving"
        try:
            return self._replay.insert(chunk)
        except zenoh.ZError as exc:
            raise ReplayError(f"chunk {chunk.seq} not sent: {exc}", timed_out=True) from exc

    @property
    def net(self) -> QNetwork:
        """The policy's network now (the current one of :attr:`weights`' pair)."""
        return self.weights.net

    @property
    def global_step(self) -> int:
        """Env steps of the whole run as this actor sees them
        (:class:`~services.actor.run_steps.RunSteps`)."""
        return self.stepping.global_step

    @property
    def outbox(self) -> Outbox | None:
        """The outbox, once the first session opened it."""
        return self.delivery.outbox if self.delivery is not None else None

    # ----------------------------------------------------------------- the loop
    def status(self) -> ActorStatus:
        elapsed, rejected = time.monotonic() - self._started, self.rejected.counts()
        return self.report.status(self.delivery, elapsed, rejected, self.sessions_reopened)

    def serve(self, max_env_steps: int | None = None) -> Served:
        """Step until ``max_env_steps``, SIGTERM or Ctrl-C; then deliver what is buffered
        (:meth:`~common.service.ServiceNode.run`). Its figures: the final counters (the
        rollout's, the outbox's and the actor's).

        A session the replay has not answered through for three ``network.timeout_s`` (while the
        actor kept asking), or one half there, is closed and a new one opened, the outbox, its
        spool and the simulators going on as they were (:mod:`services.actor.session_watch`).

        Raises:
            ActorIdTakenError: another live process holds this actor's id.
        """
        self.max_env_steps = max_env_steps
        return self.run()

    def running(self) -> AbstractContextManager[None]:
        return self.weights.thread()  # one for every session

    def declare(self, session: zenoh.Session, first: bool) -> list[object]:
        if first:  # before the spool, which is this id's
            check_id_free(session, self.keys, self.ident, self.config.network.timeout_s)
        claim = self.keys.claim("actor", self.ident, self.incarnation)
        weights, liveliness = self.weights, session.liveliness()
        self._replay = ReplayClient(
            session, self.keys, self.config.network.timeout_s, self.rejected.count,
            droppable=True,
        )  # fmt: skip
        self._stats_sub = session.declare_subscriber(self.keys.stats, zenoh.handlers.RingChannel(1))
        self.half_open.session_opened()
        held: list[object] = [
            liveliness.declare_token(claim),  # seen by --id auto
            session.declare_subscriber(weights.key, weights.inbox.put),
            # history=True: tokens that exist when the subscriber is declared are delivered too
            liveliness.declare_subscriber(
                self.keys.alive("learner", "*"), weights.on_learner_token, history=True
            ),
            liveliness.declare_subscriber(
                self.keys.alive("replay", "*"), self._on_replay_token, history=True
            ),
            session.info.declare_transport_events_listener(self._on_transport),
        ]
        publishers = TelemetryPublishers(session, self.keys)
        self.telemetry.publish_to(publishers)
        if first:
            self._begin()
        return [*held, publishers]

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        self._session = session
        self.weights.session_opened()
        self.weights.fetch_at_start(session, reopened=not first)
        return Outcome.REOPEN if self._loop(session) else Outcome.DONE

    def drain(self, session: zenoh.Session) -> Outcome:
        """At the stop: deliver what is buffered (:meth:`Delivery.drain`), reopening the
        session first where it is due; in the last session the delivery finished (what is
        unacknowledged stays spooled) and the telemetry taken off."""
        assert self.delivery is not None
        if self.delivery.drain(self._reopen_due):
            return Outcome.REOPEN
        self.delivery.finish()
        self.telemetry.remove()
        return Outcome.DONE

    def session_ended(self, session: zenoh.Session) -> None:
        self._session = self._stats_sub = None

    def stopped(self) -> Served:
        self.close()
        assert self.delivery is not None and self.outbox is not None
        if self.outbox.conflict is not None:
            raise ActorIdTakenError(f"actor id {self.ident} is taken: {self.outbox.conflict}")
        return Served(0, self.report.figures(self.delivery, self.sessions_reopened))

    def close(self) -> None:
        """Close the rollouts and the simulators (:meth:`serve` does at its end)."""
        self.stepping.close()

    def _begin(self) -> None:
        """In the first session: the delivery (what an earlier run spooled goes first), the
        first episodes."""
        path = RunPaths.of(self.config.run).actor_spool(self.ident)
        self.delivery = Delivery(self.config.actor, path, self.incarnation, self._insert)
        self.delivery.start()
        self.rollout.begin()
        log.info(
            "actor %d (incarnation %#x) of run %r stepping",
            self.ident, self.incarnation, self.config.run.name,
        )  # fmt: skip
        self._started = time.monotonic()  # steps/s counts the stepping only

    def _reopen_due(self) -> bool:
        assert self.outbox is not None and self._replay is not None
        return self.watch.reopen_due(self.outbox, self._replay)

    def _loop(self, session: zenoh.Session) -> bool:
        """Step until ``max_env_steps``, :attr:`stop`, or the replay refusing this process
        (False), or until the session is to be reopened (True)."""
        assert self.outbox is not None
        lower_priority(self._nice, self.config.actor.step_nice, "the step loop")
        while not self.stop.is_set() and self.outbox.conflict is None:
            if (
                self.max_env_steps is not None
                and self.rollout.counters.env_steps >= self.max_env_steps
            ):
                break
            if self._reopen_due():
                return True
            self.weights.refresh(session, self._in_outage())
            self._on_stats()
            self.stepping.step()
        self.counters.stepping_s = time.monotonic() - self._started
        return False


def main_auto(config: Config, slot: int | None, max_env_steps: int | None = None) -> int:
    """``tfd actor --id auto``: claim an id (:func:`~services.actor.slots.claimed_id`), then
    run as :func:`main` while holding the claim."""
    with claimed_id(config, slot) as ident:
        return main(config, ident, max_env_steps)


def main(config: Config, actor_id: int, max_env_steps: int | None = None) -> int:
    """``tfd actor``: step until SIGTERM or Ctrl-C; prints its final counters as JSON."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    node = ActorNode(config, actor_id, ServiceNode.stop_on_signals())  # before its slow start
    node.handle_signals()
    try:
        served = node.serve(max_env_steps)
    except ActorIdTakenError as exc:
        node.close()
        log.error("%s", exc)
        return 2
    print(json.dumps(served.figures), flush=True)
    return served.status
