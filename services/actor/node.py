"""The actor service: one simulator, a CPU copy of the network, experience to the replay.

The only actor module that touches Zenoh. The step loop acts epsilon-greedily on the robots'
stacks, cuts each robot's steps into chunks (:mod:`services.actor.chunker`) and puts them into a
bounded outbox; a sender thread inserts them one by one with acknowledged queries and keeps each
until it is acknowledged, resending after a timeout. While the replay is away the actor keeps
stepping until the outbox is full, then waits and says so: no experience is dropped silently.
New weights (``tfd/<run>/weights``, or the learner's ``weights/latest`` at start) are applied
between steps; weights of another variant or shape are refused with a log line.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass
from types import FrameType

import numpy as np
import torch
import zenoh

from common.bus import ReplayClient, ReplayError, session_config
from common.codec import compress
from common.config import Config
from common.exploration import epsilon, epsilon_greedy
from common.framestack import RobotStacks
from common.model import build, load_weights
from common.wire import (
    Chunk,
    EpisodeEnd,
    Keys,
    Stats,
    Weights,
    WireError,
    decode,
    encode,
)
from services.actor.chunker import ChunkBuilder, seq_base
from services.actor.env import MultiRobotEnv
from services.actor.telemetry import Observations, frames_of, poses_of

log = logging.getLogger("tfd.actor")
POLL_S = 0.1


@dataclass
class ActorCounters:
    env_steps: int = 0
    episodes: int = 0
    weights_version: int = -1
    chunks_sent: int = 0
    transitions_sent: int = 0
    resends: int = 0
    waited_full_s: float = 0.0
    stepping_s: float = 0.0
    policy_s: float = 0.0  # in the network's forward pass (where an actor's time goes)
    env_s: float = 0.0  # in the simulator's step (physics and rendering)


class ActorNode:
    """One actor: simulator, policy copy, outbox and its sender."""

    def __init__(self, config: Config, actor_id: int) -> None:
        self.config = config
        self.id = actor_id
        self.keys = Keys(config.run.name)
        self.env = MultiRobotEnv(config.world, config.reward)
        torch.set_num_threads(config.actor.torch_threads)
        self.net = build(config.learner.variant, "cpu").eval()
        self.stacks = RobotStacks(self.env.possible_agents, config.world.frame_stack)
        self.chunks = ChunkBuilder(
            actor_id, config.world.num_robots, config.actor.chunk_steps, seq_base()
        )
        self.outbox: collections.deque[Chunk] = collections.deque()
        self.cond = threading.Condition()
        self.stop = threading.Event()  # ends the step loop
        self._halt = threading.Event()  # ends the sender, after the outbox is drained
        self.counters = ActorCounters()
        self.global_step = 0  # from the replay's stats
        self.rng = np.random.default_rng(config.world.seed + 7919 * actor_id)
        self._started = time.monotonic()
        self._score, self._steps = 0.0, 0
        self._episodes_pub: zenoh.Publisher | None = None
        self._poses_pub: zenoh.Publisher | None = None
        self._frames_pub: zenoh.Publisher | None = None
        self._last_frames = -math.inf

    # ----------------------------------------------------------------- weights
    def on_weights(self, msg: Weights) -> None:
        if msg.version <= self.counters.weights_version:
            return
        if msg.variant != self.config.learner.variant:
            log.error(
                "refused weights v%d: variant %r, this actor runs %r",
                msg.version, msg.variant, self.config.learner.variant,
            )  # fmt: skip
            return
        try:
            load_weights(self.net, msg.tensors)
        except ValueError as exc:
            log.error("refused weights v%d: %s", msg.version, exc)
            return
        self.counters.weights_version = msg.version

    def _poll_weights(self, sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]]) -> None:
        sample = sub.try_recv()
        if sample is not None:
            try:
                self.on_weights(decode(sample.payload.to_bytes(), Weights))
            except WireError as exc:
                log.error("refused a weights message: %s", exc)

    # ----------------------------------------------------------------- sending
    def _sender(self, replay: ReplayClient) -> None:
        outage = False
        while not self._halt.is_set():
            with self.cond:
                if not self.outbox:
                    self.cond.wait(POLL_S)
                    continue
                chunk = self.outbox[0]
            try:
                replay.insert(chunk)
            except ReplayError as exc:
                if not outage:
                    log.warning(
                        "replay not answering (%s); %d chunks buffered", exc, len(self.outbox)
                    )
                    outage = True
                self.counters.resends += 1
                self._halt.wait(self.config.actor.retry_s)
                continue
            if outage:
                log.info("replay answering again")
                outage = False
            with self.cond:
                self.outbox.popleft()
                self.counters.chunks_sent += 1
                self.counters.transitions_sent += chunk.steps
                self.cond.notify_all()

    def _enqueue(self, chunk: Chunk) -> None:
        limit = self.config.actor.resend_buffer_chunks
        with self.cond:
            if len(self.outbox) >= limit:
                log.warning("outbox full (%d chunks): waiting for the replay", limit)
                start = time.monotonic()
                while len(self.outbox) >= limit and not self.stop.is_set():
                    self.cond.wait(POLL_S)
                self.counters.waited_full_s += time.monotonic() - start
            self.outbox.append(chunk)
            self.cond.notify_all()

    # ----------------------------------------------------------------- the loop
    def _begin_episodes(self) -> None:
        obs, _ = self.env.reset()
        self.stacks.reset(obs)
        codec = self.config.replay.codec
        for i, a in enumerate(self.env.possible_agents):
            top, fpv = compress(obs[a]["top"], codec), compress(obs[a]["fpv"], codec)
            self.chunks.begin(i, self.counters.episodes, top, fpv)
        self._telemetry(obs)

    def _telemetry(self, obs: Observations) -> None:
        """Poses every step and frames now and then, for the viewer; never waits for it."""
        if self._poses_pub is None:
            return
        c = self.counters
        self._poses_pub.put(encode(poses_of(self.env, self.id, c.episodes, c.env_steps)))
        period = self.config.actor.image_period_s
        now = time.monotonic()
        if self._frames_pub is not None and period > 0 and now - self._last_frames >= period:
            self._last_frames = now
            agents = self.env.possible_agents
            frames = frames_of(obs, agents, self.id, c.episodes, c.env_steps)
            self._frames_pub.put(encode(frames))

    def _step(self) -> None:
        cfg = self.config
        eps = epsilon(cfg.exploration, self.global_step, self.id, cfg.actor.actors)
        agents = self.env.possible_agents
        start = time.perf_counter()
        with torch.no_grad():
            q = self.net(*(self.net.prepare(torch.from_numpy(x)) for x in self.stacks.batch()))
        stepped = time.perf_counter()
        actions = epsilon_greedy(q.numpy(), eps, self.rng)
        obs, rewards, terms, truncs, infos = self.env.step(
            {a: int(actions[i]) for i, a in enumerate(agents)}
        )
        self.counters.policy_s += stepped - start
        self.counters.env_s += time.perf_counter() - stepped
        self.stacks.push(obs)
        self.counters.env_steps += 1
        codec = cfg.replay.codec
        for i, a in enumerate(agents):
            top, fpv = compress(obs[a]["top"], codec), compress(obs[a]["fpv"], codec)
            chunk = self.chunks.step(i, top, fpv, int(actions[i]), rewards[a], terms[a], truncs[a])
            if chunk is not None:
                self._enqueue(chunk)
        self._telemetry(obs)
        self._score += sum(rewards.values())
        self._steps += 1
        if not self.env.agents:
            info = infos[agents[0]]
            end = EpisodeEnd(
                self.id, self.counters.episodes, len(agents), self._score, bool(info["success"]),
                int(info["collisions"]), self._steps, self.global_step,
            )  # fmt: skip
            if self._episodes_pub is not None:
                self._episodes_pub.put(encode(end))
            self._score, self._steps = 0.0, 0
            self.counters.episodes += 1
            self._begin_episodes()

    def _on_status(self, query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, encode(self.status()))

    def status(self) -> Stats:
        c = self.counters
        elapsed = max(time.monotonic() - self._started, 1e-9)
        values = {
            "id": self.id, "env_steps": c.env_steps, "episodes": c.episodes,
            "weights_version": c.weights_version, "steps_per_s": c.env_steps / elapsed,
            "chunks_sent": c.chunks_sent, "buffered": len(self.outbox), "resends": c.resends,
            "waited_full_s": c.waited_full_s,
            "policy_ms_per_step": 1e3 * c.policy_s / max(c.env_steps, 1),
            "env_ms_per_step": 1e3 * c.env_s / max(c.env_steps, 1),
        }  # fmt: skip
        return Stats("actor", {k: float(v) for k, v in values.items()})

    def serve(self, max_env_steps: int | None = None) -> ActorCounters:
        """Step until ``max_env_steps``, SIGTERM or Ctrl-C; then deliver what is buffered."""
        with zenoh.open(session_config(self.config.network)) as session:
            token = session.liveliness().declare_token(self.keys.alive("actor", self.id))
            replay = ReplayClient(session, self.keys, self.config.network.timeout_s)
            weights_sub = session.declare_subscriber(
                self.keys.weights, zenoh.handlers.RingChannel(1)
            )
            stats_sub = session.declare_subscriber(self.keys.stats, zenoh.handlers.RingChannel(1))
            status_q = session.declare_queryable(
                self.keys.status("actor", self.id), self._on_status
            )
            drop = zenoh.CongestionControl.DROP
            self._poses_pub = session.declare_publisher(
                self.keys.telemetry_poses, congestion_control=drop
            )
            self._frames_pub = session.declare_publisher(
                self.keys.telemetry_frames, congestion_control=drop
            )
            self._episodes_pub = session.declare_publisher(
                self.keys.telemetry_episodes, congestion_control=zenoh.CongestionControl.BLOCK
            )
            for reply in session.get(self.keys.weights_latest, timeout=2.0):
                if reply.ok is not None:
                    self.on_weights(decode(reply.ok.payload.to_bytes(), Weights))
            sender = threading.Thread(target=self._sender, args=(replay,), daemon=True)
            sender.start()
            self._begin_episodes()
            log.info("actor %d of run %r stepping", self.id, self.config.run.name)
            self._started = time.monotonic()  # steps/s counts the stepping only
            while not self.stop.is_set():
                if max_env_steps is not None and self.counters.env_steps >= max_env_steps:
                    break
                self._poll_weights(weights_sub)
                stats = stats_sub.try_recv()
                if stats is not None:
                    inserted = decode(stats.payload.to_bytes(), Stats).values.get("inserted", 0.0)
                    self.global_step = int(inserted) // self.config.world.num_robots
                self._step()
            self.counters.stepping_s = time.monotonic() - self._started
            self._drain(self.config.actor.drain_s)
            self._halt.set()
            sender.join(timeout=5)
            self._poses_pub = self._frames_pub = self._episodes_pub = None
            del token, weights_sub, stats_sub, status_q
        self.env.close()
        return self.counters

    def _drain(self, timeout_s: float) -> None:
        """Give the sender a bounded time to deliver the outbox before exiting."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.outbox and time.monotonic() < deadline:
                self.cond.wait(POLL_S)
        if self.outbox:
            log.warning("exiting with %d chunks unacknowledged", len(self.outbox))

    def request_stop(self, signum: int = 0, frame: FrameType | None = None) -> None:
        self.stop.set()


def main(config: Config, actor_id: int, max_env_steps: int | None = None) -> int:
    """``tfd actor``: step until SIGTERM or Ctrl-C; prints its final counters as JSON."""
    node = ActorNode(config, actor_id)
    signal.signal(signal.SIGTERM, node.request_stop)
    signal.signal(signal.SIGINT, node.request_stop)
    counters = node.serve(max_env_steps)
    print(json.dumps(counters.__dict__), flush=True)
    return 0
