"""The actor service: its simulators, its copy of the network, experience to the replay.

The actor's node wires its parts onto the Zenoh session through
:meth:`~common.service.ServiceNode.run`: the step loop acts epsilon-greedily on the robots'
stacks (:mod:`services.actor.policy`, :mod:`services.actor.rollout`), cuts each robot's steps
into chunks (:mod:`services.actor.chunker`) and hands them to the delivery
(:mod:`services.actor.delivery`: the outbox, its spool and sender); new weights come through
:mod:`services.actor.weights_in`, on a thread of their own and never during a forward; a
session found half there (:mod:`services.actor.halfopen`) or one the replay stopped answering
through is reopened. Every payload from a peer is decoded through
:meth:`~common.service.ServiceNode.decode`; a bad one is counted (``rejected``) and refused.

One process per actor id (:mod:`services.actor.claim`): before it touches its spool or steps,
the actor looks for the id's liveliness token; if another process holds it, the actor exits with
status 2 (:class:`~services.actor.claim.ActorIdTakenError`). Two started at the same moment both
pass that check; the replay then refuses the second one's chunks (``incarnation``) and it exits
the same way.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import sys
import threading
import time
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass

import numpy as np
import torch
import zenoh

from common.bus import (
    ReplayClient,
    ReplayError,
    session_config,
)
from common.config import Config
from common.cpu import lower_priority, nice_now
from common.diskspace import free_bytes
from common.exploration import epsilon
from common.model import QNetwork, build_network
from common.precision import torch_device
from common.run_record import RunPaths, new_incarnation
from common.seeds import policy_seed, simulator_seed
from common.service import Outcome, Served, ServiceNode
from common.wire import (
    Ack,
    ActorStatus,
    Chunk,
    EpisodeEnd,
    Frames,
    Keys,
    Poses,
    ReplayStatus,
    encode,
)
from services.actor.chunker import ChunkBuilder, ChunkSink
from services.actor.claim import ActorIdTakenError, check_id_free, claim_actor_id
from services.actor.delivery import Delivery
from services.actor.env import MultiRobotEnv, Simulator
from services.actor.halfopen import HalfOpenDetector
from services.actor.outbox import Outbox, OutboxCounters
from services.actor.policy import assemble_policy
from services.actor.rollout import Rollout
from services.actor.simproc import SimProcess
from services.actor.telemetry import TelemetrySink
from services.actor.vector import Rollouts, forward_batches, overlap_on
from services.actor.weights_in import WeightsIn

log = logging.getLogger("tfd.actor")
# The actor process's GIL switch interval (Python's default is 5 ms): a thread that wants the
# GIL asks the holder to let go after this long, so Zenoh's callbacks and the weights thread
# wait less behind the step loop, which keeps the GIL for whole simulator calls.
SWITCH_INTERVAL_S = 0.0005


@dataclass
class ActorCounters:
    """What the actor counts besides stepping (the rollout) and sending (the outbox)."""

    weights_version: int = -1
    weights_applied_at: float = math.nan  # time.time() when it was applied
    weights_arrived_at: float = math.nan  # time.time() when that publication reached this actor
    learner_restarts: int = 0  # weights taken below the version held, from a new learner
    stepping_s: float = 0.0


class _Publishers:
    """The actor's telemetry as a :class:`~services.actor.telemetry.TelemetryReceiver` over
    Zenoh: poses and frames may be dropped under congestion, episode ends never are."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
        self.poses = session.declare_publisher(keys.telemetry_poses, congestion_control=drop)
        self.frames = session.declare_publisher(keys.telemetry_frames, congestion_control=drop)
        self.episodes = session.declare_publisher(keys.telemetry_episodes, congestion_control=block)

    def on_poses(self, msg: Poses) -> None:
        self.poses.put(encode(msg))

    def on_frames(self, msg: Frames) -> None:
        self.frames.put(encode(msg))

    def on_episode(self, msg: EpisodeEnd) -> None:
        self.episodes.put(encode(msg))


class _Every:
    """True at most once per ``period_s`` of the monotonic clock (never when it is <= 0)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last = -math.inf

    def __call__(self, env_steps: int) -> bool:
        now = time.monotonic()
        if self.period_s <= 0 or now - self._last < self.period_s:
            return False
        self._last = now
        return True


class ActorNode(ServiceNode):
    """One actor: simulator, policy copy, outbox and its sender; :attr:`stop` ends the step
    loop."""

    def __init__(self, config: Config, actor_id: int, stop: threading.Event | None = None) -> None:
        super().__init__(config, "actor", actor_id, stop)
        ac, robots = config.actor, config.world.num_robots
        self.sims = (  # with overlap, the simulators live in a process of their own
            SimProcess(config.world, config.reward, ac.envs, ac.step_nice)
            if overlap_on(ac.overlap, ac.envs) else None
        )  # fmt: skip
        self.envs: list[Simulator] = (
            list(self.sims.envs) if self.sims is not None
            else [MultiRobotEnv(config.world, config.reward) for _ in range(ac.envs)]
        )  # fmt: skip
        for k, env in enumerate(self.envs):  # each simulator its own episode stream
            env.reset(seed=simulator_seed(config.world.seed, actor_id, k))
        torch.set_num_threads(config.actor.torch_threads)
        device = torch_device(config.actor.device, "actor.device")
        ready = assemble_policy(
            build_network(config.learner.variant, device).eval(),
            np.random.default_rng(policy_seed(config.world.seed, actor_id)),
            forward_batches(ac.envs, robots, self.sims is not None), ac.precision, ac.compile,
            swapped=True,
        )  # fmt: skip
        assert ready.nets is not None
        self.policy = ready.policy
        self.precision, self.compiled = ready.precision, ready.compiled
        log.info("actor %d policy on %s, precision %s", actor_id, device,
                 self.precision.describe())  # fmt: skip
        self.incarnation = new_incarnation()  # names this process's chunks, and sends them
        self.chunks = ChunkBuilder(actor_id, robots * ac.envs, ac.chunk_steps, self.incarnation)
        self.delivery: Delivery | None = None  # opened in the first session
        self.counters = ActorCounters()
        self.weights = WeightsIn(  # publications load into the spare copy of the pair
            ready.nets, self.precision.precision == "bf16", config.learner.variant, self.keys,
            self.counters, self.rejected, self.decode,
        )  # fmt: skip
        self.half_open = HalfOpenDetector(config.network.timeout_s)  # when it reopens a session
        self._session: zenoh.Session | None = None  # of the loop now, for _idle's asks
        self._stats_sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        self.max_env_steps: int | None = None  # serve()'s
        self._replay: ReplayClient | None = None  # of the session open now
        self._telemetry: list[TelemetrySink] = []
        self._nice = nice_now()  # the step loop's goes actor.step_nice above it (common.cpu)
        self._replay_steps = 0  # the replay's count of env steps at its last stats...
        self._steps_then = 0  # ... and this actor's env steps when they arrived
        self.rollout = self._rollouts()
        log.info("actor %d policy forward %s", actor_id, self.compiled.describe())
        if ac.envs > 1:
            where = f"on (simulators in process {self.sims.pid})" if self.sims else "off"
            log.info("actor %d steps %d simulators (%d robots), overlap %s", actor_id, ac.envs,
                     robots * ac.envs, where)  # fmt: skip
        self._started = time.monotonic()

    def _rollouts(self) -> Rollouts:
        """The simulators' rollouts under one policy, its forward compiled or not
        (:attr:`compiled`); each step in this process gives way to a weights load before each
        simulator step and each render (:meth:`WeightsIn.give_way`)."""
        config, ident, robots = self.config, self.ident, self.config.world.num_robots
        numbers = itertools.count()  # one episode numbering across the simulators
        rollouts = Rollouts(
            [
                Rollout(
                    env, self.policy,
                    [ChunkSink(self.chunks, self._enqueue, offset=k * robots)],
                    config.replay.codec, actor=ident, global_step=lambda: self.global_step,
                    numbers=lambda: next(numbers), sim=k,
                )
                for k, env in enumerate(self.envs)
            ],
            self.policy, self.sims,
        )  # fmt: skip
        for env in self.envs:  # in this process (with overlap, the simulators hold no GIL here)
            if isinstance(env, MultiRobotEnv):
                env.give_way = self.weights.give_way
        return rollouts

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
        """A transport of this session opened (Zenoh's thread): after the session's first, a
        reconnect, which :attr:`half_open` watches for the tokens it should bring."""
        if event.kind == zenoh.SampleKind.PUT:
            self.half_open.transport_opened(time.monotonic())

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

    @property
    def net(self) -> QNetwork:
        """The policy's network now (of :attr:`nets`)."""
        return self.weights.net

    @property
    def global_step(self) -> int:
        """Env steps of the whole run as this actor sees them: the replay's count at its last
        stats plus this actor's steps since (which the replay has not counted yet), so epsilon
        never lags behind what the actor itself has done."""
        return self._replay_steps + self.rollout.counters.env_steps - self._steps_then

    # ----------------------------------------------------------------- the loop
    def _step(self) -> None:
        cfg = self.config
        eps = epsilon(cfg.exploration, self.global_step, self.ident, cfg.actor.actors)
        self.rollout.step(eps)

    def status(self) -> ActorStatus:
        c, r = self.counters, self.rollout.counters
        o = self.outbox.totals() if self.outbox is not None else OutboxCounters()
        elapsed = max(time.monotonic() - self._started, 1e-9)
        return ActorStatus(
            actor=self.ident, env_steps=r.env_steps, episodes=r.episodes,
            weights_version=c.weights_version, steps_per_s=r.env_steps / elapsed,
            chunks_sent=o.chunks_sent, buffered=len(self.outbox or ()), resends=o.resends,
            state=self.outbox.state if self.outbox is not None else "ok",
            waited_s=o.waited_s, throttled_s=o.throttled_s, outage_s=o.outage_s,
            dropped=o.dropped, duplicates=o.duplicates, refused=o.refused, stale=o.stale,
            policy_ms_per_step=1e3 * r.policy_s / max(r.env_steps, 1),
            env_ms_per_step=1e3 * r.env_s / max(r.env_steps, 1), rejected=self.rejected.counts(),
            precision=f"{self.precision.describe()}; forward {self.compiled.describe()}",
            weights_applied_at=c.weights_applied_at,
            sessions_reopened=self.sessions_reopened,
            weights_arrived_at=c.weights_arrived_at,
            disk_full=self.delivery.spool.disk.full if self.delivery is not None else "",
            free_bytes=free_bytes(RunPaths.of(self.config.run).dir),
            last_delivered_s=(self.outbox.clock() if self.outbox is not None else math.nan)
            - o.last_ack_at,
            incarnation=self.incarnation,
        )  # fmt: skip

    def serve(self, max_env_steps: int | None = None) -> Served:
        """Step until ``max_env_steps``, SIGTERM or Ctrl-C; then deliver what is buffered
        (:meth:`~common.service.ServiceNode.run`). Its figures: the final counters (the
        rollout's, the outbox's and the actor's).

        A session the replay has not answered through for three ``network.timeout_s`` (while the
        actor kept asking), or one half there (:mod:`services.actor.halfopen`), is closed and a
        new one opened, the outbox, its spool and the simulators going on as they were: only a
        new session (a new Zenoh id, fresh routes at the router) mends a half-open one.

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
            # history: a token this session finds at its start counts as one that appeared
            liveliness.declare_subscriber(
                self.keys.alive("learner", "*"), weights.on_learner_token, history=True
            ),
            liveliness.declare_subscriber(
                self.keys.alive("replay", "*"), self._on_replay_token, history=True
            ),
            session.info.declare_transport_events_listener(self._on_transport),
        ]
        publishers = _Publishers(session, self.keys)
        if first:
            self._begin(publishers)
        for sink in self._telemetry:
            sink.recorder = publishers
        return [*held, publishers]

    def serve_session(self, session: zenoh.Session, first: bool) -> Outcome:
        self._session = session
        self.weights.session_opened()
        self.weights.fetch_at_start(session, reopened=not first)
        return Outcome.REOPEN if self._loop(session) else Outcome.DONE

    def drain(self, session: zenoh.Session) -> Outcome:
        if self._drain():
            return Outcome.REOPEN
        self._finish()
        return Outcome.DONE

    def session_ended(self, session: zenoh.Session) -> None:
        self._session = self._stats_sub = None

    def stopped(self) -> Served:
        self.close()
        assert self.outbox is not None
        if self.outbox.conflict is not None:
            raise ActorIdTakenError(f"actor id {self.ident} is taken: {self.outbox.conflict}")
        return Served(0, {
            **asdict(self.rollout.counters),
            **asdict(self.outbox.counters),
            **asdict(self.counters),
            "sessions_reopened": self.sessions_reopened,
            "overlap": self.rollout.overlap,  # the simulators stepped while the policy ran
            "compiled": self.compiled.precision == "compiled",  # the policy's forward
        })  # fmt: skip

    def close(self) -> None:
        """Close the rollouts and the simulators (:meth:`serve` does at its end)."""
        self.rollout.close()
        for env in self.envs:
            env.close()

    @property
    def outbox(self) -> Outbox | None:
        """The outbox, once the first session opened it."""
        return self.delivery.outbox if self.delivery is not None else None

    def _begin(self, publishers: _Publishers) -> None:
        """In the first session: the delivery (what an earlier run spooled goes first),
        telemetry for each simulator, the first episodes."""
        path = RunPaths.of(self.config.run).actor_spool(self.ident)
        self.delivery = Delivery(self.config.actor, path, self.incarnation, self._insert)
        period = self.config.actor.image_period_s
        self._telemetry = [  # the viewer draws each simulator as an arena of its own
            TelemetrySink(r.env, self.ident, publishers, _Every(period), k)
            for k, r in enumerate(self.rollout.rollouts)
        ]
        for r, sink in zip(self.rollout.rollouts, self._telemetry, strict=True):
            r.sinks.append(sink)
        self.delivery.start()
        self.rollout.begin()
        log.info(
            "actor %d (incarnation %#x) of run %r stepping",
            self.ident, self.incarnation, self.config.run.name,
        )  # fmt: skip
        self._started = time.monotonic()  # steps/s counts the stepping only

    def _stuck(self) -> bool:
        """Chunks wait and the replay has not answered through this session for too long
        (:meth:`ReplayClient.silent_s`; logged)."""
        assert self.outbox is not None and self._replay is not None
        silent = self._replay.silent_s() if len(self.outbox) else None
        if silent is None:
            return False
        log.warning(
            "no answer from the replay for %.0f s through this session: reopening it "
            "(%d chunks buffered)", silent, len(self.outbox),
        )  # fmt: skip
        return True

    def _split(self) -> bool:
        """True (logged) when :attr:`half_open` finds this session half there: reopen it."""
        assert self.outbox is not None
        reopen = False
        for finding in self.half_open.check(time.monotonic(), self.outbox.last_outage):
            (log.warning if finding.reopen else log.info)("%s", finding.message)
            reopen = reopen or finding.reopen
        return reopen

    def _drain(self) -> bool:
        """At the stop: deliver what is buffered (:meth:`Delivery.drain`); True if the session
        is to be reopened first."""
        assert self.delivery is not None
        return self.delivery.drain(lambda: self._stuck() or self._split())

    def _finish(self) -> None:
        """At the stop, in the last session: the delivery finished (what is unacknowledged
        stays spooled), the telemetry taken off."""
        assert self.delivery is not None
        self.delivery.finish()
        for r, sink in zip(self.rollout.rollouts, self._telemetry, strict=True):
            r.sinks.remove(sink)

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
            if self._stuck() or self._split():
                return True
            self.weights.refresh(session, self._in_outage())
            self._poll_stats()
            self._step()
        self.counters.stepping_s = time.monotonic() - self._started
        return False

    def _insert(self, chunk: Chunk) -> Ack:
        """The outbox's insert: through the session open now. One caught by the session's
        close (a reopen) is unanswered: the outbox sends it again."""
        assert self._replay is not None, "chunks are sent only while serving"
        try:
            return self._replay.insert(chunk)
        except zenoh.ZError as exc:
            raise ReplayError(f"chunk {chunk.seq} not sent: {exc}", timed_out=True) from exc

    def _poll_stats(self) -> None:
        sample = self._stats_sub.try_recv() if self._stats_sub is not None else None
        if sample is not None:
            msg = self.decode(sample.key_expr, sample.payload.to_bytes(), ReplayStatus)
            if msg is not None:
                self._replay_steps = msg.inserted // self.config.world.num_robots
                self._steps_then = self.rollout.counters.env_steps


def main_auto(config: Config, slot: int | None, max_env_steps: int | None = None) -> int:
    """``tfd actor --id auto``: claim an id (the one ``slot`` had, when free), then run as
    :func:`main` while holding the claim."""
    slot_file = RunPaths.of(config.run).dir / f"actor-slot-{slot}.id" if slot is not None else None
    preferred = None
    if slot_file is not None and slot_file.is_file() and slot_file.read_text().strip().isdigit():
        preferred = int(slot_file.read_text())
    with zenoh.open(session_config(config.network, "actor")) as session:
        ident, token = claim_actor_id(session, config, preferred)
        log.info("claimed actor id %d", ident)
        if slot_file is not None:
            slot_file.parent.mkdir(parents=True, exist_ok=True)
            slot_file.write_text(f"{ident}\n")
        try:
            return main(config, ident, max_env_steps)
        finally:
            del token  # the claim goes with the process's stop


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
