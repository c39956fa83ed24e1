"""The actor service: one simulator, a CPU copy of the network, experience to the replay.

The only actor module that touches Zenoh. The step loop acts epsilon-greedily on the robots'
stacks, cuts each robot's steps into chunks (:mod:`services.actor.chunker`) and puts them into
the outbox (:mod:`services.actor.outbox`); a sender thread inserts them one by one with
acknowledged queries and keeps each (spooled) until it is acknowledged. Under back-pressure the
step loop runs at most ``actor.max_inflight_chunks`` ahead of the replay; while the replay does
not answer it buffers up to ``actor.outage_buffer_chunks`` / ``outage_buffer_s`` and then drops
the oldest unsent chunks, counted. New weights (``tfd/<run>/weights``, or ``weights/bf16``
where the policy runs in bf16; the learner's ``weights/latest`` at start) are applied as they
arrive, on a thread of their own and never during a forward; the step loop runs at a lower CPU
priority than that thread (``actor.step_nice``, :mod:`common.cpu`). Every payload from a peer
is decoded through :meth:`~common.service.ServiceNode.decode`, and weights that are not
float32 (or bfloat16, for a bf16 policy), not finite, of another variant or shape, or too far
ahead in version are refused and counted (``rejected``): the actor keeps the last good ones.

One process per actor id: at start the actor draws its incarnation (a random 63-bit id; its
chunks are named ``(actor, incarnation, seq)`` with ``seq`` from 0) and, before it touches its
spool or steps, looks for the id's liveliness token; if another process holds it, the actor
exits with status 2 (:class:`ActorIdTakenError`). Two started at the same moment both pass that
check; the replay then refuses the second one's chunks (``incarnation``) and it exits the same way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

import numpy as np
import torch
import zenoh

from common.bus import (
    ACROSS_HOSTS,
    WEIGHTS_PRIORITY,
    ReplayClient,
    ReplayError,
    session_config,
)
from common.config import Config
from common.cpu import lower_priority, nice_now
from common.diskspace import free_bytes
from common.exploration import epsilon
from common.model import QNetwork, build_network, load_weights, to_bf16, weights_to_bytes
from common.precision import Choice, torch_device
from common.run_record import RunPaths, new_incarnation
from common.service import ServiceNode
from common.wire import (
    LATEST_DTYPE,
    MAX_VERSION_JUMP,
    Ack,
    ActorStatus,
    Chunk,
    EpisodeEnd,
    Frames,
    Keys,
    Poses,
    ReplayStatus,
    Weights,
    decode,
    encode,
)
from services.actor.chunker import ChunkBuilder, ChunkSink
from services.actor.env import MultiRobotEnv, Simulator
from services.actor.outbox import Outbox, OutboxCounters
from services.actor.rollout import (
    Policy,
    Rollout,
    SwappedNetwork,
    choose_policy_compile,
    choose_policy_precision,
)
from services.actor.simproc import SimProcess
from services.actor.spool import Spool, recover
from services.actor.telemetry import TelemetrySink
from services.actor.vector import Rollouts, overlap_on

SIM_SEED_STRIDE = 1_000_003  # simulator k > 0 of an actor starts its stream this far apart
log = logging.getLogger("tfd.actor")
POLL_S = 0.1
ID_CHECK_S = 1.0  # how long a starting actor looks for its id's token once connected
CLAIM_SETTLE_S = 0.5  # a claimer waits this long for rival claims of the same id
WEIGHTS_REFRESH_S = 10.0  # with no publication for this long, an actor asks weights/latest
LATEST_TIMEOUT_S = 2.0  # an ask of weights/latest waits this long for its reply
# A publication's load waits at most this long for the step loop to give way (a load alone
# is ~5 ms); past it the two share the GIL as before.
GIVE_WAY_S = 0.5
# The actor process's GIL switch interval (Python's default is 5 ms): a thread that wants the
# GIL asks the holder to let go after this long, so Zenoh's callbacks and the weights thread
# wait less behind the step loop. Against a thread stepping a simulator, decoding and loading
# the bf16 payload took a median 31 / 30 ms at 0.5 ms against 65 / 79 ms at 5 ms (p90 42-51
# against 146-166 ms; /tmp script, four alternating runs of 25 loads).
SWITCH_INTERVAL_S = 0.0005
# Zenoh's link lease (its default, kept): a silence this long closes a link on either side
LEASE_S = 10.0
# An outage of at least the lease that ended without the replay's liveliness token coming back
# to this session means its link did not come back as a new transport: the router took it into
# its stale one (eclipse-zenoh/zenoh#2806) or the old TCP connection lived through the cut. The
# actor reopens the session this long after the outage ended, or after a link that came back
# as a new transport brought no token (ActorNode._split). A link that came back whole brought
# the token 0.00-0.19 s after it (18 reconnects in six partition runs, logged "came back
# whole").
SPLIT_S = 1.0
# after a heal (or an outage), an ask that got no answer (the reply of megabytes goes with
# DROP) is made again, this many times, at least this far apart, before the 10 s refresh
LATEST_RETRIES, LATEST_RETRY_S = 5, 1.0
# An outage's end, or a reopened session's start, asks weights/latest unless the learner's
# newest weights came this recently (the ask of a session reopened after a heal, answered
# before the replay's acks resumed; the old session's, answered just before the reopen):
# each ask brings a reply of megabytes, and after a heal the asks of every actor on the host
# come at once. In the router's trace of four partition runs (RUST_LOG, a /tmp patch), 21
# asks went within 1 s of a weights/latest reply, and 10 replies were lost in the learner's
# own queue to the router, each with its final, so that the ask hung to its timeout.
FRESH_S = 2.0


class ActorIdTakenError(RuntimeError):
    """Another live process holds this actor id (``tfd actor`` exits with status 2)."""


@dataclass
class ActorCounters:
    """What the actor counts besides stepping (the rollout) and sending (the outbox)."""

    weights_version: int = -1
    weights_applied_at: float = math.nan  # time.time() when it was applied
    weights_arrived_at: float = math.nan  # time.time() when that publication reached this actor
    sessions_reopened: int = 0  # after the replay went unanswered through one (see serve)
    learner_restarts: int = 0  # weights taken below the version held, from a new learner
    stepping_s: float = 0.0


class _Publishers:
    """The actor's telemetry as a :class:`~services.actor.telemetry.Recorder` over Zenoh: poses
    and frames may be dropped under congestion, episode ends never are."""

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
        for k, env in enumerate(self.envs[1:], 1):  # each simulator its own episode stream
            env.reset(seed=config.world.seed + 7919 * actor_id + SIM_SEED_STRIDE * k)
        self.env = self.envs[0]  # the first simulator
        torch.set_num_threads(config.actor.torch_threads)
        device = torch_device(config.actor.device, "actor.device")
        net = build_network(config.learner.variant, device).eval()
        if config.actor.precision == "auto":
            self.precision = choose_policy_precision(net, robots * ac.envs)
        else:
            self.precision = Choice(config.actor.precision)
        log.info("actor %d policy on %s, precision %s", actor_id, device,
                 self.precision.describe())  # fmt: skip
        # a forward under bf16 autocast rounds each weight to bf16: the same actions from the
        # learner's bfloat16 publication, half the bytes, held in a network kept in bf16 so
        # that no forward casts them again (common.model.load_weights, to_bf16)
        self._bf16 = self.precision.precision == "bf16"
        # weights are loaded into a spare copy while the policy acts on the other
        self.nets = SwappedNetwork(to_bf16(net) if self._bf16 else net)
        self._weights_key = self.keys.weights_bf16 if self._bf16 else self.keys.weights
        self.incarnation = new_incarnation()  # names this process's chunks, and sends them
        self.chunks = ChunkBuilder(actor_id, robots * ac.envs, ac.chunk_steps, self.incarnation)
        self.outbox: Outbox | None = None  # made with the session's replay client
        self.spool: Spool | None = None
        self._halt = threading.Event()  # ends the sender, after the outbox is drained
        self.counters = ActorCounters()
        self._learners: set[int] = set()  # incarnations of the learners whose weights it took
        self._applying = threading.RLock()  # the weights thread or the step loop (weights/latest)
        self._session: zenoh.Session | None = None  # of the loop now, for _idle's asks
        self._replay: ReplayClient | None = None  # of the session open now
        self._telemetry: list[TelemetrySink] = []
        self._sender: threading.Thread | None = None
        self._nice = nice_now()  # the step loop's goes actor.step_nice above it (common.cpu)
        self._drain_until: float | None = None  # once the stop's drain began
        # monotonic: weights applied, asked for; and when this actor last knew it held the
        # learner's newest (it applied some, or a weights/latest reply brought none newer)
        self._weights_at = self._weights_asked = self._current_at = -math.inf
        self._was_outage = False
        self._learner_back = threading.Event()  # a learner's token appeared: ask its weights
        # monotonic: the replay's token, a learner's token, last appeared
        self._replay_seen_at = self._learner_seen_at = -math.inf
        self._outage_checked: tuple[float, float] | None = None  # the last outage _split saw
        self._reconnected_at: float | None = None  # monotonic: the session's link came back
        # cleared from a publication's arrival until it is applied: the step loop gives way
        self._no_load = threading.Event()
        self._no_load.set()
        # weights publications for the weights thread; one that arrives stops the step loop
        # at its next render until it is applied
        self.inbox = Newest(self._no_load.clear)
        self._latest_tries = 0  # asks of weights/latest still to make until one is answered
        self._latest: zenoh.handlers.Handler[zenoh.Reply] | None = None  # the ask in flight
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
        simulator step and each render (:meth:`_give_way`)."""
        config, ident, robots = self.config, self.ident, self.config.world.num_robots
        rng = np.random.default_rng(config.world.seed + 7919 * ident)
        policy = Policy(self.nets, rng, self.precision.precision)
        numbers = itertools.count()  # one episode numbering across the simulators
        rollouts = Rollouts(
            [
                Rollout(
                    env, policy, [ChunkSink(self.chunks, self._enqueue, offset=k * robots)],
                    config.replay.codec, actor=ident, global_step=lambda: self.global_step,
                    numbers=lambda: next(numbers), sim=k,
                )
                for k, env in enumerate(self.envs)
            ],
            policy, self.sims,
        )  # fmt: skip
        for env in self.envs:  # in this process (with overlap, the simulators hold no GIL here)
            if isinstance(env, MultiRobotEnv):
                env.give_way = self._give_way
        policy.forward, self.compiled = choose_policy_compile(
            self.nets.current, rollouts.batches, self.precision.precision, config.actor.compile
        )
        return rollouts

    # ----------------------------------------------------------------- weights
    def on_weights(
        self, msg: Weights, key: str = "weights", arrived_at: float | None = None
    ) -> None:
        """Apply ``msg`` if its version is above the one held, or if it comes from a learner
        incarnation this actor has never taken weights from: a new learner process may number
        below what this actor holds (say, one resumed from an older checkpoint), and it is
        the learner now. Anything else at or below the held version is old news and ignored.
        Refused (counted in ``rejected`` under ``key``, the last good weights kept): another
        variant, other names or shapes, a dtype other than float32 (or bfloat16, for a bf16
        policy), a NaN or infinite value, or a version more than
        :data:`~common.wire.MAX_VERSION_JUMP` ahead of the held one (which would make every
        later publication look old)."""
        with self._applying:  # the weights thread and the step loop (weights/latest) both apply
            self._apply(msg, key, time.time() if arrived_at is None else arrived_at)

    def _apply(self, msg: Weights, key: str, arrived_at: float) -> None:
        held = self.counters.weights_version
        new_learner = msg.incarnation not in self._learners
        if msg.version <= held and not new_learner:
            return
        if held >= 0 and msg.version - held > MAX_VERSION_JUMP:
            why = f"version {msg.version} jumps more than {MAX_VERSION_JUMP} over v{held}"
            self.rejected.count(key, why)
            return
        if msg.variant != self.config.learner.variant:
            why = f"variant {msg.variant!r}, this actor runs {self.config.learner.variant!r}"
            self.rejected.count(key, f"weights v{msg.version}: {why}")
            return
        try:
            self._load(msg.tensors)
        except ValueError as exc:
            self.rejected.count(key, f"weights v{msg.version}: {exc}")
            return
        if msg.version <= held:
            log.info(
                "took weights v%d of a new learner (incarnation %d) over v%d",
                msg.version, msg.incarnation, held,
            )  # fmt: skip
            self.counters.learner_restarts += 1
        self._learners.add(msg.incarnation)
        self.counters.weights_version = msg.version
        self.counters.weights_applied_at = time.time()
        self.counters.weights_arrived_at = arrived_at
        self._weights_at = self._current_at = time.monotonic()

    def _fetch_latest(self, session: zenoh.Session, catch_up: bool = False) -> None:
        """Ask the learner for its newest weights (``weights/latest``) and wait for them: when
        a session opens, before the first steps (the later asks, which never wait, are
        :meth:`_refresh_weights`'). A reopened session (``catch_up``) that got none this way
        (the router had not yet told it of the learner, or the reply was lost) asks again
        from the step loop, as after an outage; one that holds weights newer than
        :data:`FRESH_S` (the old session's last ask was answered) asks nothing."""
        if catch_up and self._holds_newest(time.monotonic()):
            return
        took = False
        for reply in self._ask_latest(session):
            took = self._take_latest(reply) or took
        if catch_up and not took:
            self._latest_tries = LATEST_RETRIES

    def _holds_newest(self, now: float) -> bool:
        """Whether the learner's newest weights came within :data:`FRESH_S`: an ask now would
        bring what is held, or one publication short of the next."""
        return now - self._current_at < FRESH_S

    def _ask_latest(self, session: zenoh.Session) -> zenoh.handlers.Handler[zenoh.Reply]:
        self._weights_asked = time.monotonic()
        key = self.keys.weights_latest  # a bf16 policy asks for half the bytes
        selector = f"{key}?{LATEST_DTYPE}=bf16" if self._bf16 else key
        return session.get(
            selector, timeout=LATEST_TIMEOUT_S, congestion_control=ACROSS_HOSTS,
            priority=WEIGHTS_PRIORITY,
        )  # fmt: skip

    def _take_latest(self, reply: zenoh.Reply) -> bool:
        """Apply the weights of a ``weights/latest`` reply; True if it held weights."""
        if reply.ok is None:
            return False
        key = self.keys.weights_latest
        took = self._take(key, reply.ok.payload.to_bytes(), key)
        if took:  # applied, or old news: the learner's newest is held either way
            self._current_at = time.monotonic()
        return took

    def _take(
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

    def _on_learner_token(self, sample: zenoh.Sample) -> None:
        """A learner's liveliness token appeared (Zenoh's thread): this session reaches a
        learner again, after a partition healed (a client drops every token it saw when its
        link goes, and is told them again once it is back) or a learner's restart."""
        if sample.kind == zenoh.SampleKind.PUT:
            self._learner_seen_at = time.monotonic()
            self._learner_back.set()

    def _on_replay_token(self, sample: zenoh.Sample) -> None:
        """The replay's token appeared (Zenoh's thread): the insert in flight, sent perhaps
        into a cut that has healed, is sent again now rather than at its timeout. When it last
        appeared is kept for :meth:`_split`."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._replay_seen_at = time.monotonic()
        replay = self._replay
        if replay is not None:
            if self.outbox is not None and self.outbox.state == "outage":
                log.info("the replay is in view again: sending the chunk in flight again now")
            replay.interrupt()

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        """A transport of this session opened (Zenoh's thread): after the session's first, a
        reconnect, which :meth:`_split` watches for the tokens it should bring."""
        if event.kind == zenoh.SampleKind.PUT:
            self._reconnected_at = time.monotonic()

    def _refresh_weights(self, session: zenoh.Session) -> None:
        """From the step loop, never waiting: ask ``weights/latest`` as soon as a learner's
        token appears again, once an outage is over, or when the weights are
        :data:`WEIGHTS_REFRESH_S` old (the inserts of an outage may wait out their timeout
        before the outbox sees the replay back; the token comes within a second of the link),
        and take its reply when it has come. After the first two, an ask that ends or times
        out (:data:`LATEST_TIMEOUT_S`) with no weights is made again, :data:`LATEST_RETRIES`
        times and :data:`LATEST_RETRY_S` apart at least, unless a publication comes first.
        A trigger that would bring what is held is skipped: an outage's end within
        :data:`FRESH_S` of the newest weights, a token older than them."""
        assert self.outbox is not None
        state, now = self.outbox.state, time.monotonic()
        recovered = self._was_outage and state != "outage"
        self._was_outage = state == "outage"
        if recovered and self._holds_newest(now):
            recovered = False  # the newest weights came since the link did (a reopen's ask)
        back = self._learner_back.is_set()
        if back:
            self._learner_back.clear()
            # a token a session finds at its start (history) is old news if the newest
            # weights came since: the start's ask, answered with what this actor held or newer
            back = self._current_at < self._learner_seen_at
        if back:
            log.info("a learner is in view: asking for its newest weights")
        if self._latest is not None:
            self._poll_latest(self._latest, now)
        if self._weights_at >= self._weights_asked:
            self._latest_tries = 0  # a publication came since the last ask
        if recovered or back:
            self._latest_tries = LATEST_RETRIES
            self._latest = None  # one in flight went before the link came back: ask anew
        stale = now - max(self._weights_at, self._weights_asked) > WEIGHTS_REFRESH_S
        due = self._latest_tries > 0 and now - self._weights_asked >= LATEST_RETRY_S
        if self._latest is None and (recovered or back or due or stale):
            self._latest = self._ask_latest(session)

    def _poll_latest(self, replies: zenoh.handlers.Handler[zenoh.Reply], now: float) -> None:
        """The ask in flight: its weights taken, or its end or timeout with none (a try)."""
        try:
            reply, ended = replies.try_recv(), False
        except zenoh.ZError:  # "empty and closed": the query is over, no weights came
            reply, ended = None, True
        if reply is not None and self._take_latest(reply):
            if self._latest_tries:
                log.info("weights/latest answered in %.2f s (ask %d of a catch-up): v%d",
                         now - self._weights_asked, LATEST_RETRIES + 1 - self._latest_tries,
                         self.counters.weights_version)  # fmt: skip
            self._latest, self._latest_tries = None, 0
        elif ended or now - self._weights_asked >= LATEST_TIMEOUT_S:
            self._latest = None
            if self._latest_tries:
                log.info("weights/latest: no weights for ask %d of a catch-up (%s after %.2f s)",
                         LATEST_RETRIES + 1 - self._latest_tries,
                         "ended" if ended else "unanswered", now - self._weights_asked)  # fmt: skip
            if self._latest_tries == 1:
                log.warning("weights/latest unanswered %d times: asking again in %g s",
                            LATEST_RETRIES, WEIGHTS_REFRESH_S)  # fmt: skip
            self._latest_tries = max(self._latest_tries - 1, 0)

    @contextlib.contextmanager
    def _weights_thread(self, inbox: Newest) -> Iterator[None]:
        """The weights thread (:meth:`_take_weights`) taking from ``inbox`` while the block
        runs; started before the step loop lowers its own priority, which threads inherit."""
        done = threading.Event()
        taker = threading.Thread(
            target=self._take_weights, args=(inbox, done), name="weights", daemon=True
        )
        taker.start()
        try:
            yield
        finally:
            done.set()
            taker.join(timeout=5)

    def _take_weights(self, inbox: Newest, done: threading.Event) -> None:
        """The weights thread: each publication is decoded and applied as it arrives, not at
        the step loop's next turn (a step of K simulators is tens of milliseconds), and at
        the process's own priority, above the step loop's (``actor.step_nice``); the forward
        waits for the load, never the other way round."""
        try:
            self._rehearse_weights()
        except Exception:  # a rehearsal only: publications are taken all the same
            log.exception("rehearsing a weights load failed")
        while not done.is_set():
            taken = inbox.take(POLL_S)
            if taken is None:
                continue
            sample, arrived_at = taken
            self._no_load.clear()  # (the put did) the step loop waits at its next render
            try:
                self._take(sample.key_expr, sample.payload.to_bytes(), arrived_at=arrived_at)
            except Exception:  # a bug here must not end the thread: the loop asks as well
                log.exception("applying a weights publication failed")
            finally:
                self._no_load.set()

    def _rehearse_weights(self) -> None:
        """The weights thread, first: decode a publication of the policy's own weights, in the
        dtype this actor subscribes to, and load it into each copy of :attr:`nets` (the values
        the policy acts with unchanged, nothing counted). A thread's first decode and first
        load into each copy pay for what later ones reuse (its allocator arena's first
        buffers of a payload's size, torch's first calls): at 4 actors on 2 cores, a first bf16
        publication took 8 ms of CPU to decode and 22-28 ms to load, the first load into the
        other copy up to 11, against 0.5 and 3 ms later. Paid here, no publication waits."""
        dtype = torch.bfloat16 if self._bf16 else torch.float32
        with self._applying:  # not between a weights/latest reply and the copy it went into
            payload = encode(Weights(0, 0, self.config.learner.variant,
                                     weights_to_bytes(self.nets.current, dtype)))  # fmt: skip
            for _ in range(2):  # each load fills the spare copy, which then is the current one
                self._load(decode(payload, Weights).tensors)

    def _load(self, tensors: bytes) -> None:
        """Load safetensors bytes into the spare copy of :attr:`nets`, which then acts
        (:func:`~common.model.load_weights`: ``ValueError`` and nothing changed if refused)."""
        self.nets.load(functools.partial(load_weights, data=tensors, bf16=self._bf16))

    def _give_way(self) -> None:
        """The step loop, before each simulator step in this process and before each of its
        camera renders (``MultiRobotEnv.give_way``): from the moment a publication
        arrives until the weights thread has applied it, wait (at most :data:`GIVE_WAY_S`).
        PyBullet keeps the GIL for the whole of each call, a render ~2.6 ms of CPU (more when
        the scheduler pauses the step loop, which runs at a lower priority), and every call
        into torch the load makes gives the GIL up and must win it back; standing aside, the
        loop lets the load run alone. Against a thread stepping a simulator, decoding and
        loading the bf16 payload took a median 7 ms this way (p90 9-15 ms) against 34 ms
        sharing the GIL (p90 43-45 ms; /tmp script, 25 loads per run)."""
        if not self._no_load.is_set() and not self._no_load.wait(GIVE_WAY_S):
            self._no_load.set()  # a load this long (or a lost one) need not stop every render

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
            self._refresh_weights(self._session)

    @property
    def net(self) -> QNetwork:
        """The policy's network now (of :attr:`nets`)."""
        return self.nets.current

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
            sessions_reopened=c.sessions_reopened,
            weights_arrived_at=c.weights_arrived_at,
            disk_full=self.spool.disk.full if self.spool is not None else "",
            free_bytes=free_bytes(RunPaths.of(self.config.run).dir),
            last_delivered_s=(self.outbox.clock() if self.outbox is not None else math.nan)
            - o.last_ack_at,
        )  # fmt: skip

    def serve(self, max_env_steps: int | None = None) -> dict[str, float]:
        """Step until ``max_env_steps``, SIGTERM or Ctrl-C; then deliver what is buffered.
        Returns the final counters (the rollout's and the actor's).

        A session the replay has not answered through for three ``network.timeout_s`` (while the
        actor kept asking) is closed and a new one opened, the outbox, its spool and the
        simulators going on as they were: after a partition heals, a Zenoh client session can
        come back with its token seen but no query reaching it or its replies reaching it, and
        only a new session (a new Zenoh id, fresh routes at the router) mends that."""
        first, reopen, inbox = True, True, self.inbox
        with self._weights_thread(inbox):  # one for every session
            while reopen:
                with self.open_session() as session:
                    if first:
                        self._check_id_free(session)  # before the spool, which is this id's
                    claim = self.keys.claim("actor", self.ident, self.incarnation)
                    claim_token = session.liveliness().declare_token(claim)  # seen by --id auto
                    self._replay = ReplayClient(
                        session, self.keys, self.config.network.timeout_s, self.rejected.count,
                        across_hosts=True,
                    )  # fmt: skip
                    weights_sub = session.declare_subscriber(self._weights_key, inbox.put)
                    stats_sub = session.declare_subscriber(
                        self.keys.stats, zenoh.handlers.RingChannel(1)
                    )
                    learner_sub = session.liveliness().declare_subscriber(  # history: as below
                        self.keys.alive("learner", "*"), self._on_learner_token, history=True
                    )
                    replay_sub = session.liveliness().declare_subscriber(  # history: the token
                        self.keys.alive("replay", "*"), self._on_replay_token, history=True
                    )  # seen by this session, also one it finds at its start
                    self._reconnected_at = None
                    transports = session.info.declare_transport_events_listener(self._on_transport)
                    publishers = _Publishers(session, self.keys)
                    if first:
                        self._begin(publishers)
                    for sink in self._telemetry:
                        sink.recorder = publishers
                    self.announce(session)
                    self._session = session
                    self._latest = None  # an ask of the session before never answers
                    self._fetch_latest(session, catch_up=not first)
                    first = False
                    reopen = self._loop(session, stats_sub, max_env_steps) or self._drain()
                    if not reopen:
                        self._finish()
                    self._session = None
                    del weights_sub, stats_sub, learner_sub, replay_sub, transports
                    del publishers, claim_token
                self.counters.sessions_reopened += reopen
        self.rollout.close()
        for env in self.envs:
            env.close()
        assert self.outbox is not None
        if self.outbox.conflict is not None:
            raise ActorIdTakenError(f"actor id {self.ident} is taken: {self.outbox.conflict}")
        return {
            **asdict(self.rollout.counters),
            **asdict(self.outbox.counters),
            **asdict(self.counters),
            "overlap": self.rollout.overlap,  # the simulators stepped while the policy ran
            "compiled": self.compiled.precision == "compiled",  # the policy's forward
        }

    def _begin(self, publishers: _Publishers) -> None:
        """In the first session: the outbox and its sender (what an earlier run spooled goes
        first), telemetry for each simulator, the first episodes."""
        outbox, spooled = self._open_outbox()
        period = self.config.actor.image_period_s
        self._telemetry = [  # the viewer draws each simulator as an arena of its own
            TelemetrySink(r.env, self.ident, publishers, _Every(period), k)
            for k, r in enumerate(self.rollout.rollouts)
        ]
        for r, sink in zip(self.rollout.rollouts, self._telemetry, strict=True):
            r.sinks.append(sink)
        self._sender = threading.Thread(target=outbox.run, args=(self._halt,), daemon=True)
        self._sender.start()
        outbox.resume([dataclasses.replace(c, sender=self.incarnation) for c in spooled])
        self.rollout.begin()
        log.info(
            "actor %d (incarnation %#x) of run %r stepping",
            self.ident, self.incarnation, self.config.run.name,
        )  # fmt: skip
        self._started = time.monotonic()  # steps/s counts the stepping only

    def _drain(self) -> bool:
        """At the stop: deliver what is buffered, for ``actor.drain_s`` in all (the rest stays
        in the spool); True if the session is to be reopened first."""
        outbox = self.outbox
        assert outbox is not None
        if self._drain_until is None:
            self._drain_until = time.monotonic() + self.config.actor.drain_s
            log.info(
                "stopping: delivering %d buffered chunks (at most %g s)",
                len(outbox), self.config.actor.drain_s,
            )  # fmt: skip
        while outbox.conflict is None and time.monotonic() < self._drain_until:
            if not outbox.drain(min(1.0, self._drain_until - time.monotonic())):
                break
            if self._stuck() or self._split():
                return True
        return False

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
        """True (logged) :data:`SPLIT_S` after the session's link came back as a new transport
        (:meth:`_on_transport`), or after an outage of at least :data:`LEASE_S` of silence
        ended, without the replay's liveliness token coming back to this session. A link that
        came back as a new transport brings the tokens again; one that did not leaves the
        session half there: Zenoh's router took the reconnect into its stale transport, which
        sends no declarations again (eclipse-zenoh/zenoh#2806), or the old TCP connection lived
        through the cut and comes back at its next retransmission, seconds later. Inserts can
        go through, while the learner's token, publications and queries to this actor stay
        away (the partition test saw 5-11 s of it). A new session mends it at once."""
        assert self.outbox is not None
        back, now = self._reconnected_at, time.monotonic()
        if back is not None and self._replay_seen_at >= back:
            log.info(
                "this session's link came back whole: the replay's token %.2f s after it",
                self._replay_seen_at - back,
            )  # fmt: skip
            self._reconnected_at = back = None  # the reconnect brought the replay's token
        if back is not None and now - back >= SPLIT_S:
            self._reconnected_at = None
            log.warning(
                "this session's link came back %.0f s ago without the replay's liveliness "
                "token: the router took it into a stale transport; reopening it", now - back,
            )  # fmt: skip
            return True
        outage = self.outbox.last_outage
        if outage is None or outage == self._outage_checked:
            return False
        began, ended = outage
        silent_from = began - self.config.network.timeout_s  # its first unanswered insert
        if ended - silent_from < LEASE_S or self._replay_seen_at >= silent_from:
            self._outage_checked = outage  # too short to close a link, or the token came back
            return False
        if now - ended < SPLIT_S:
            return False
        self._outage_checked = outage
        log.warning(
            "%.0f s without the replay ended but its liveliness token has not come back: this "
            "session's link came back into a stale transport; reopening it", ended - silent_from,
        )  # fmt: skip
        return True

    def _finish(self) -> None:
        """At the stop, in the last session: stop the sender, close the spool (what is still
        unacknowledged stays in it), take the telemetry off."""
        outbox, spool = self.outbox, self.spool
        assert outbox is not None and spool is not None
        left = len(outbox)
        if left:
            log.warning("%d chunks unacknowledged: kept in %s for the next start",
                        left, spool.path)  # fmt: skip
        self._halt.set()
        if self._sender is not None:
            self._sender.join(timeout=5)
        spool.close()
        for r, sink in zip(self.rollout.rollouts, self._telemetry, strict=True):
            r.sinks.remove(sink)

    def _loop(
        self,
        session: zenoh.Session,
        stats_sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]],
        max_env_steps: int | None,
    ) -> bool:
        """Step until ``max_env_steps``, :attr:`stop`, or the replay refusing this process
        (False), or until the session is to be reopened (True)."""
        assert self.outbox is not None
        lower_priority(self._nice, self.config.actor.step_nice, "the step loop")
        while not self.stop.is_set() and self.outbox.conflict is None:
            if max_env_steps is not None and self.rollout.counters.env_steps >= max_env_steps:
                break
            if self._stuck() or self._split():
                return True
            self._refresh_weights(session)
            self._poll_stats(stats_sub)
            self._step()
        self.counters.stepping_s = time.monotonic() - self._started
        return False

    def _check_id_free(self, session: zenoh.Session) -> None:
        """Raise :class:`ActorIdTakenError` if another process holds this id's liveliness token.

        Tokens reach a session a few milliseconds after it connects, so this waits for a
        connection (at most ``network.timeout_s``), then looks for :data:`ID_CHECK_S`. With no
        router or peer to ask, it says so and lets the actor start: the replay still refuses a
        second live process under one id.
        """
        key = self.keys.alive("actor", self.ident)
        if not _wait_connected(session, self.config.network.timeout_s):
            log.warning("no router or peer: actor id %d not checked", self.ident)
            return
        deadline = time.monotonic() + ID_CHECK_S
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in session.liveliness().get(key, timeout=ID_CHECK_S)):
                raise ActorIdTakenError(
                    f"actor id {self.ident} is already alive in run {self.config.run.name!r} "
                    f"(another process holds {key}): give this actor another --id"
                )
            time.sleep(POLL_S / 2)

    def _open_outbox(self) -> tuple[Outbox, list[Chunk]]:
        """The outbox (with its spool), and the chunks an earlier run spooled and never
        delivered (to be sent before anything new)."""
        path = RunPaths.of(self.config.run).actor_spool(self.ident)
        spooled = recover(path, self.config.actor.spool_max_bytes)
        if spooled:
            log.info("%d chunks an earlier run left undelivered: sending them first", len(spooled))
        self.spool = Spool(path, spooled)
        ac = self.config.actor
        self.outbox = Outbox(
            self._insert, ac.max_inflight_chunks, ac.outage_buffer_chunks, ac.outage_buffer_s,
            ac.retry_s, spool=self.spool,
        )  # fmt: skip
        return self.outbox, spooled

    def _insert(self, chunk: Chunk) -> Ack:
        """The outbox's insert: through the session open now. One caught by the session's
        close (a reopen) is unanswered: the outbox sends it again."""
        assert self._replay is not None, "chunks are sent only while serving"
        try:
            return self._replay.insert(chunk)
        except zenoh.ZError as exc:
            raise ReplayError(f"chunk {chunk.seq} not sent: {exc}", timed_out=True) from exc

    def _poll_stats(self, sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]]) -> None:
        sample = sub.try_recv()
        if sample is not None:
            msg = self.decode(sample.key_expr, sample.payload.to_bytes(), ReplayStatus)
            if msg is not None:
                self._replay_steps = msg.inserted // self.config.world.num_robots
                self._steps_then = self.rollout.counters.env_steps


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


def _ids(session: zenoh.Session, key: str, position: int) -> list[tuple[int, str]]:
    """The (id, rest) of the liveliness tokens matching ``key``, by the id's ``position`` among
    the key's chunks below the run's prefix."""
    out = []
    for reply in session.liveliness().get(key, timeout=ID_CHECK_S):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) > position and parts[position].isdigit():
                out.append((int(parts[position]), "/".join(parts[position + 1 :])))
    return out


def claim_actor_id(
    session: zenoh.Session, config: Config, preferred: int | None
) -> tuple[int, zenoh.LivelinessToken]:
    """Claim a free actor id: ``preferred`` if free, else the lowest free one; returns it and
    the claim token (hold it for the process's life).

    An id is taken while a claim token ``claim/actor/<id>/<nonce>`` or an ``alive/actor/<id>``
    token exists. The claimer declares its token and waits :data:`CLAIM_SETTLE_S` (far longer
    than a token takes to reach every session); of the claims it then sees on that id, the
    smallest nonce keeps it and the others try again (the winner's token now marks it taken).
    The replay's refusal of a second live process under one id is the last guard.

    Raises:
        RuntimeError: no id up to ``replay.max_actor_id`` is free.
    """
    keys = Keys(config.run.name)
    nonce = new_incarnation()
    rng = np.random.default_rng(nonce)
    _wait_connected(session, config.network.timeout_s)
    while True:
        taken = {i for i, _ in _ids(session, keys.claim("actor", "*", "*"), 4)}
        taken |= {i for i, _ in _ids(session, keys.alive("actor", "*"), 4)}
        free = [i for i in range(config.replay.max_actor_id + 1) if i not in taken]
        if not free:
            raise RuntimeError(f"no free actor id up to replay.max_actor_id in run {keys.run!r}")
        ident = preferred if preferred in free else free[0]
        token = session.liveliness().declare_token(keys.claim("actor", ident, nonce))
        time.sleep(CLAIM_SETTLE_S)
        rivals = [
            int(n) for _, n in _ids(session, keys.claim("actor", ident, "*"), 4) if n.isdigit()
        ]
        if min(rivals, default=nonce) >= nonce:
            return ident, token
        del token  # a dropped token is undeclared
        log.info("actor id %d claimed by another process at once: trying another", ident)
        time.sleep(float(rng.uniform(0, CLAIM_SETTLE_S / 2)))


def _wait_connected(session: zenoh.Session, timeout_s: float) -> bool:
    """Until the session has a router or a peer (at most ``timeout_s``); whether it has."""
    info = session.info
    deadline = time.monotonic() + timeout_s
    while not (list(info.routers_zid()) or list(info.peers_zid())):
        if time.monotonic() >= deadline:
            return False
        time.sleep(POLL_S)
    return True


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
        counters = node.serve(max_env_steps)
    except ActorIdTakenError as exc:
        for env in node.envs:
            env.close()
        log.error("%s", exc)
        return 2
    print(json.dumps(counters), flush=True)
    return 0
