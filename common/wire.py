"""The wire contract: every message, key expression and codec that crosses a process boundary.

Messages are msgpack maps ``{"v": SCHEMA_VERSION, "kind": ..., ...}``; arrays travel as
``{"dtype", "shape", "data"}`` with raw bytes; frames as compressed blobs (``common.codec``).
No pickle anywhere. :func:`decode` checks the size, the version, the kind and every field, and
raises :class:`WireError` with a short ``reason`` (one of :data:`REASONS`) and a message that says
what and where; nothing that fails reaches storage.

Transition semantics (one robot, one episode): ``obs[t]`` is the observation before step ``t``;
``action[t]`` is taken at ``obs[t]``; ``reward[t]`` and ``terminal[t]`` are its result and
``obs[t + 1]`` the observation after it. ``terminal`` means no bootstrap; a truncation (the step
limit) ends the episode but still bootstraps from ``obs[t + 1]``.

A :class:`Chunk` carries the transitions ``first_step .. first_step + K - 1`` of one robot's
episode and the frames ``obs[first_step - context + 1] .. obs[first_step + K]``, where
``context = min(first_step, frame_stack - 1) + 1``: the frames needed to rebuild its first
stacks, so a chunk is self-contained; the replay stores a context frame only if it does not hold
it yet. A chunk is named by ``(actor, incarnation, seq)``: the incarnation is a random id the
actor process draws at start and ``seq`` counts its chunks from 0, so no clock is trusted and two
processes never share a name.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np
import numpy.typing as npt

from common.config import MAX_ROBOTS
from common.framestack import FRAME_STACK

# bump when a message's fields change; a peer of another version is refused with reason "version"
SCHEMA_VERSION = 9
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_FRAME_BYTES = 64 * 1024
MAX_SAMPLE_ROWS = 4096
MAX_MOVERS = 64  # telemetry bounds: what a viewer accepts from one message
MAX_IMAGE_PX = 512
MAX_COUNTED_KEYS = 64  # entries of a status's ``rejected`` map
MAX_ENVS = 64  # simulators of one actor (actor.envs)
MAX_VERSION_JUMP = 10**6  # weights more versions ahead than this of the held ones are refused
# why a message was turned away: the first seven fail validation (WireError); the replay refuses
# a valid chunk as "stale" (below its duplicate filter's window), "incarnation" (another live
# process holds its actor id) or "range" (outside what this run allows: robot, actor id, steps
# per chunk, a frame that does not decode to the run's image size)
REASONS = (
    "oversized", "malformed", "version", "kind", "field", "dtype", "shape", "stale", "incarnation",
    "range",
)  # fmt: skip
THROTTLE_REASONS = ("rate", "queue", "disk")
NAMESPACE = "tfd"


class WireError(ValueError):
    """A message that fails validation; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.detail = message


# ----------------------------------------------------------------- key expressions
class _Key:
    """A key expression below the run's prefix, read as an attribute of :class:`Keys`."""

    def __init__(self, suffix: str) -> None:
        self.suffix = suffix

    def __get__(self, keys: Keys, owner: type[Keys]) -> str:
        return f"{keys.prefix}/{self.suffix}"


# The parameter of a weights/latest ask that names the dtype wanted: "bf16" (an actor acting in
# bf16: half the bytes, 3.1 instead of 6.2 MB for the paper's network) or "float32" (the same as
# none). A learner answers bf16 once a publication has made them, else float32, which a bf16
# actor takes as well.
LATEST_DTYPE = "dtype"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run: two runs on one Zenoh network never see each other.

    Every key and wildcard of the system is spelled here once. ``Keys.ANY_RUN`` (``run`` = ``*``)
    gives the same expressions across every run: the router's access control rules
    (:mod:`common.auth`) are built from it."""

    run: str
    any_run: bool = False  # only for ANY_RUN: ``run`` is the wildcard ``*``

    ANY_RUN: ClassVar[Keys]

    def __post_init__(self) -> None:
        wildcard = self.any_run and self.run == "*"
        if not wildcard and (not self.run or any(c in self.run for c in "/*$?#")):
            raise ValueError(f"run name {self.run!r} cannot be used in a key expression")

    @property
    def prefix(self) -> str:
        return f"{NAMESPACE}/{self.run}"

    insert = _Key("replay/insert")
    sample = _Key("replay/sample")
    priorities = _Key("replay/priorities")
    stats = _Key("replay/stats")
    weights = _Key("weights")  # float32
    weights_bf16 = _Key("weights/bf16")  # the same, in bfloat16, for actors acting in bf16
    weights_latest = _Key("weights/latest")  # float32, or ?dtype=bf16 (LATEST_DTYPE)
    telemetry_poses = _Key("telemetry/poses")
    telemetry_episodes = _Key("telemetry/episodes")
    telemetry_frames = _Key("telemetry/frames")
    config = _Key("config")  # the learner serves the run's resolved configuration

    def claim(self, service: str, ident: int | str = "*", nonce: int | str = "*") -> str:
        """A liveliness token that claims an id (``tfd actor --id auto``, :mod:`services.join`)."""
        return f"{self.prefix}/claim/{service}/{ident}/{nonce}"

    def status(self, service: str, ident: int | str = 0) -> str:
        return f"{self.prefix}/status/{service}/{ident}"

    def alive(self, service: str, ident: int | str = 0) -> str:
        return f"{self.prefix}/alive/{service}/{ident}"

    def named(self, key: str) -> str:
        """What a ``status/``, ``alive/`` or ``claim/`` key of this run names: the part after
        the kind (``actor/3``)."""
        return key.removeprefix(f"{self.prefix}/").partition("/")[2]

    @property
    def every_status(self) -> str:
        """Every service's status queryable: one ask reaches them all."""
        return f"{self.prefix}/status/**"

    @property
    def every_alive(self) -> str:
        """Every service's liveliness token."""
        return f"{self.prefix}/alive/**"

    @property
    def every_claim(self) -> str:
        """Every id claim's liveliness token."""
        return f"{self.prefix}/claim/**"


Keys.ANY_RUN = Keys("*", any_run=True)


# ----------------------------------------------------------------- messages
@dataclass(frozen=True)
class Chunk:
    """Consecutive transitions of one robot's episode, self-contained (see the module doc)."""

    actor: int
    seq: int  # counts the incarnation's chunks from 0; a resend keeps it
    robot: int
    episode: int  # per actor incarnation and robot
    first_step: int
    top: list[bytes]  # [context + K] compressed frames
    fpv: list[bytes]
    actions: npt.NDArray[np.uint8]  # [K]
    rewards: npt.NDArray[np.float32]  # [K]
    terminal: npt.NDArray[np.bool_]  # [K], only the last may be true
    truncated: bool = False  # the episode ends after the last step, bootstrapping
    weights_version: int = -1  # the weights in force when the chunk was cut (-1: none yet)
    final: bool = False  # sent while the actor stops: admitted past the rate limiter
    incarnation: int = 0  # the actor process that cut it: a random id drawn at its start
    sender: int = 0  # the incarnation of the process sending it: the cutter, or a successor
    # resending what the cutter left undelivered

    @property
    def context(self) -> int:
        return min(self.first_step, FRAME_STACK - 1) + 1

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def ends_episode(self) -> bool:
        return bool(self.terminal[-1]) or self.truncated


@dataclass(frozen=True)
class Ack:
    actor: int
    seq: int
    stored: int  # transitions stored by this insert; 0 for a duplicate
    duplicate: bool = False


@dataclass(frozen=True)
class Throttled:
    """The replay's answer to an insert it holds back: nothing was stored; send the same chunk
    again after ``retry_after_ms`` (back-pressure, not an outage). ``reason`` says why: "rate"
    (the rate limiter waits for the learner), "queue" (its insert queue is full) or "disk" (its
    log cannot take the chunk for want of space: it is taken again once space is back)."""

    actor: int
    seq: int
    retry_after_ms: int
    reason: str = "rate"


@dataclass(frozen=True)
class SampleRequest:
    batch: int
    timeout_ms: int = 10_000  # the asker waits this long; later the replay drops the request
    weights_version: int = -1  # the asking learner's current version (the replay's freshness)


@dataclass(frozen=True)
class Sample:
    """A mini-batch as stored: unique frame blobs and, per row, indices into them (decoded into
    tensors by :func:`common.batch.to_batch`)."""

    ids: npt.NDArray[np.int64]  # [B] transition ids (insert order, never reused)
    actions: npt.NDArray[np.int64]  # [B]
    rewards: npt.NDArray[np.float32]  # [B]
    terminal: npt.NDArray[np.bool_]  # [B] no bootstrap
    index: npt.NDArray[
        np.int64
    ]  # [B, frame_stack + 1] into the blob lists: s = [:, :-1], s' = [:, 1:]
    top: list[bytes]  # [U] unique frames
    fpv: list[bytes]  # [U]
    weights: npt.NDArray[np.float32] | None = None  # [B] importance weights (prioritised replay)
    next_index: npt.NDArray[np.int64] | None = None  # [B, frame_stack] s' of an n-step sample
    discounts: npt.NDArray[np.float32] | None = None  # [B] gamma**m or 0, for n-step samples
    versions: npt.NDArray[np.int32] | None = None  # [B] weights version that acted, -1 unknown

    def state_index(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Frame indices of ``s`` and ``s'``, ``[B, frame_stack]`` each."""
        s = self.index[:, :-1]
        return s, self.index[:, 1:] if self.next_index is None else self.next_index


@dataclass(frozen=True)
class Priorities:
    ids: npt.NDArray[np.int64]
    priorities: npt.NDArray[np.float32]


# ----------------------------------------------------------------- status figures
@dataclass(frozen=True)
class ReplayStatus:
    """The replay's figures: its status reply, also published on ``replay/stats`` every
    ``replay.stats_interval_s`` (the actors read ``inserted`` for their exploration schedule).
    Rates are since the previous status the replay gave."""

    service: ClassVar[str] = "replay"
    size: int  # transitions stored now
    inserted: int  # transitions ever stored (ids are never reused)
    sampled: int  # rows ever sampled (the rate limiter's count)
    insert_per_s: float
    sample_per_s: float
    frame_bytes: int  # compressed frames held
    frames_held: int
    duplicates: int  # resent chunks acknowledged without storing
    insert_blocked_s: float  # time inserts waited for the rate limiter, in total
    sample_blocked_s: float
    capacity: int
    # bad messages by reason (REASONS); ``rejected`` below counts them by key
    refused_by_reason: dict[str, int] = field(default_factory=dict)
    # freshness of the experience arriving: the learner's version (from its sample requests)
    # minus the chunk's acting version, and seconds since the replay first saw that version;
    # over the last stats window with inserts (NaN until measured)
    insert_lag_versions_mean: float = math.nan
    insert_lag_versions_p95: float = math.nan
    insert_lag_s_mean: float = math.nan
    insert_lag_s_p95: float = math.nan
    rejected: dict[str, int] = field(default_factory=dict)  # refused payloads by key
    host: str = ""  # the host name of the service's machine
    address: str = ""  # the address it reaches the router from
    disk_full: str = ""  # what it cannot write for want of space, comma-separated (diskspace)
    free_bytes: int = -1  # free on the run folder's disk at the last such failure; -1 unknown


@dataclass(frozen=True)
class LearnerStatus:
    """The learner's figures; ``loss`` and ``mean_q`` are those of the latest update.

    The policy lag is that of the rows trained in the latest logging window that had any with a
    known acting version (NaN until then): in versions, the learner's version minus the row's;
    in seconds, from the publication of the row's version to its training (only versions this
    process published)."""

    service: ClassVar[str] = "learner"
    updates: int
    weights_version: int
    updates_per_s: float  # since this process started
    episodes: int  # finished episodes recorded in the run
    loss: float
    mean_q: float
    lag_versions_mean: float = math.nan
    lag_versions_p95: float = math.nan
    lag_s_mean: float = math.nan
    lag_s_p95: float = math.nan
    skipped_updates: int = 0  # a non-finite loss or gradient: not applied
    bad_samples: int = 0  # sample replies that failed to decode or held a bad frame
    rejected: dict[str, int] = field(default_factory=dict)  # refused payloads by key
    host: str = ""  # the host name of the service's machine
    address: str = ""  # the address it reaches the router from
    precision: str = ""  # of its forward passes, and how it was chosen
    sessions_reopened: int = 0  # the replay unanswered through one (docs/operations.md)
    disk_full: str = ""  # what it cannot write for want of space, comma-separated (diskspace)
    free_bytes: int = -1  # free on the run folder's disk at the last such failure; -1 unknown


@dataclass(frozen=True)
class ActorStatus:
    """One actor's figures since it started; ``weights_version`` is -1 until it has applied
    weights (the viewer plots how far it lags behind the learner's)."""

    service: ClassVar[str] = "actor"
    actor: int
    env_steps: int
    episodes: int
    weights_version: int
    steps_per_s: float  # since stepping began
    chunks_sent: int  # acknowledged by the replay
    buffered: int  # chunks in the outbox, not yet acknowledged
    resends: int  # sends after the replay did not answer
    state: str  # the sender's: "ok", "throttled" (back-pressure) or "outage" (no answer)
    waited_s: float  # the step loop blocked on back-pressure, in total
    throttled_s: float  # the sender held back by the replay's rate limiter, in total
    outage_s: float  # the sender without answers from the replay, in total
    dropped: int  # unsent chunks dropped from a full outage buffer
    duplicates: int  # acknowledged as already stored (resends whose first ack was lost)
    refused: int  # refused by the replay (malformed, or another live process holds the id)
    stale: int  # refused as below the replay's duplicate window (dropped)
    policy_ms_per_step: float
    env_ms_per_step: float
    # refused payloads by key; "weights": not applied (variant, dtype, shape, NaN, version jump)
    rejected: dict[str, int] = field(default_factory=dict)
    last_delivered_s: float = math.nan  # seconds since its last acknowledged chunk
    host: str = ""  # the host name of the service's machine
    address: str = ""  # the address it reaches the router from
    precision: str = ""  # of its forward passes, and how it was chosen
    # when it applied the weights it holds, in seconds since the epoch on its own clock (NaN
    # before any): publish -> applied, measured by a publisher that shares the clock
    weights_applied_at: float = math.nan
    sessions_reopened: int = 0  # the replay unanswered through one (docs/operations.md)
    # when those weights reached it (its subscriber's callback; for a weights/latest reply,
    # when its step loop took it), on the same clock: publish -> arrived is the network's
    # share, arrived -> applied the actor's decode and load
    weights_arrived_at: float = math.nan
    disk_full: str = ""  # what it cannot write for want of space, comma-separated (diskspace)
    free_bytes: int = -1  # free on the run folder's disk at the last such failure; -1 unknown
    incarnation: int = 0  # this process's (its chunks carry it): a restarted actor has a new one


@dataclass(frozen=True)
class ViewerStatus:
    """The viewer's message counts."""

    service: ClassVar[str] = "viewer"
    drawn: int
    dropped: int  # never drawn: the inbox was full, or still held it at the stop
    rejected: dict[str, int] = field(default_factory=dict)  # failed to decode or draw, by key
    host: str = ""  # the host name of the service's machine
    address: str = ""  # the address it reaches the router from


Status = ReplayStatus | LearnerStatus | ActorStatus | ViewerStatus


@dataclass(frozen=True)
class Weights:
    """Network weights as safetensors bytes; ``version`` increases with every publication, also
    across learner restarts. ``incarnation`` is the publishing learner's random 63-bit id, drawn
    at its start: an actor takes a version at or below the one it holds only from an
    incarnation it has never seen, i.e. a new learner."""

    version: int
    update: int
    variant: str
    tensors: bytes
    incarnation: int = 0  # 0: a publisher that does not say (benchmarks, tests)


@dataclass(frozen=True)
class Poses:
    """Telemetry, fire-and-forget: one actor's world after a reset or a step.

    ``step`` is the actor's env-step count; the first message of an episode holds its start.
    """

    actor: int
    episode: int
    step: int
    poses: npt.NDArray[np.float32]  # [N, 3] robots: x, y, heading (rad)
    movers: npt.NDArray[np.float32]  # [M, 3] moving obstacles: x, y, direction (rad)
    targets: npt.NDArray[np.float32]  # [N, 2] target centres
    sim: int = 0  # which of the actor's simulators (actor.envs)


@dataclass(frozen=True)
class Frames:
    """Telemetry, fire-and-forget: the single frames each robot saw at ``step`` (for a person)."""

    actor: int
    episode: int
    step: int
    top: npt.NDArray[np.uint8]  # [N, H, W] grayscale
    fpv: npt.NDArray[np.uint8]  # [N, H, W]
    sim: int = 0  # which of the actor's simulators (actor.envs)


@dataclass(frozen=True)
class EpisodeEnd:
    """Telemetry: one finished episode of one actor (a line of ``episodes.jsonl``)."""

    actor: int
    episode: int
    robots: int
    score: float
    success: bool
    collisions: int
    steps: int
    global_step: int
    sim: int = 0  # which of the actor's simulators (actor.envs)


@dataclass(frozen=True)
class RunConfigText:
    """The run's resolved configuration as TOML (``config.toml``) and its SHA-256 (hex), served
    by the learner on ``config`` for hosts that join the run (``tfd join``)."""

    toml: str
    sha256: str


@dataclass(frozen=True)
class ErrorReply:
    reason: str
    message: str


Message = (
    Chunk
    | Ack
    | Throttled
    | SampleRequest
    | Sample
    | Priorities
    | ReplayStatus
    | LearnerStatus
    | ActorStatus
    | ViewerStatus
    | Weights
    | Poses
    | Frames
    | EpisodeEnd
    | RunConfigText
    | ErrorReply
)
KIND_OF: dict[type[Any], str] = {
    Chunk: "chunk",
    Ack: "ack",
    Throttled: "throttled",
    SampleRequest: "sample_request",
    Sample: "sample",
    Priorities: "priorities",
    ReplayStatus: "replay_status",
    LearnerStatus: "learner_status",
    ActorStatus: "actor_status",
    ViewerStatus: "viewer_status",
    Weights: "weights",
    Poses: "poses",
    Frames: "frames",
    EpisodeEnd: "episode",
    RunConfigText: "run_config",
    ErrorReply: "error",
}
M = TypeVar("M")
T = TypeVar("T")


def _array(a: npt.NDArray[Any]) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg``."""
    body: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": KIND_OF[type(msg)]}
    if isinstance(msg, Chunk):
        body |= {
            "actor": msg.actor, "seq": msg.seq, "robot": msg.robot, "episode": msg.episode,
            "first_step": msg.first_step, "top": msg.top, "fpv": msg.fpv,
            "actions": _array(msg.actions), "rewards": _array(msg.rewards),
            "terminal": _array(msg.terminal), "truncated": msg.truncated,
            "weights_version": msg.weights_version, "final": msg.final,
            "incarnation": msg.incarnation, "sender": msg.sender,
        }  # fmt: skip
    elif isinstance(msg, Sample):
        weights = msg.weights if msg.weights is not None else np.ones(len(msg.ids), np.float32)
        versions = msg.versions if msg.versions is not None else np.full(len(msg.ids), -1)
        body |= {
            "ids": _array(msg.ids), "actions": _array(msg.actions.astype(np.uint8)),
            "rewards": _array(msg.rewards), "terminal": _array(msg.terminal),
            "index": _array(msg.index.astype(np.int32)), "top": msg.top, "fpv": msg.fpv,
            "weights": _array(weights), "versions": _array(versions.astype(np.int32)),
        }  # fmt: skip
        if msg.next_index is not None and msg.discounts is not None:
            body["next_index"] = _array(msg.next_index.astype(np.int32))
            body["discounts"] = _array(msg.discounts.astype(np.float32))
    elif isinstance(msg, Priorities):
        body |= {"ids": _array(msg.ids), "priorities": _array(msg.priorities)}
    elif isinstance(msg, Poses):
        body |= {"actor": msg.actor, "episode": msg.episode, "step": msg.step, "sim": msg.sim}
        for name in ("poses", "movers", "targets"):
            body[name] = _array(getattr(msg, name).astype(np.float32))
    elif isinstance(msg, Frames):
        body |= {"actor": msg.actor, "episode": msg.episode, "step": msg.step, "sim": msg.sim}
        body |= {"top": _array(msg.top), "fpv": _array(msg.fpv)}
    else:
        body |= msg.__dict__
    packed: bytes = msgpack.packb(body, use_bin_type=True)
    return packed


# ----------------------------------------------------------------- validation
class _Reader:
    """Typed access to the fields of one decoded map, raising WireError naming the field."""

    def __init__(self, body: dict[str, Any], kind: str) -> None:
        self.body, self.kind = body, kind

    def _get(self, name: str) -> Any:
        if name not in self.body:
            raise WireError("field", f"{self.kind}: missing field {name!r}")
        return self.body[name]

    def integer(self, name: str, minimum: int = 0) -> int:
        value = self._get(name)
        if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value < 2**63:
            raise WireError(
                "field", f"{self.kind}.{name}: expected an integer >= {minimum} (int64)"
            )
        return value

    def _typed(self, name: str, kind: type[T], what: str) -> T:
        value = self._get(name)
        if not isinstance(value, kind):
            raise WireError("field", f"{self.kind}.{name}: expected {what}")
        return value

    def boolean(self, name: str) -> bool:
        return self._typed(name, bool, "a boolean")

    def text(self, name: str) -> str:
        return self._typed(name, str, "a string")

    def data(self, name: str) -> bytes:
        return self._typed(name, bytes, "bytes")

    def blobs(self, name: str) -> list[bytes]:
        value = self._get(name)
        if not isinstance(value, list) or not set(map(type, value)) <= {bytes}:
            raise WireError("field", f"{self.kind}.{name}: expected a list of byte strings")
        sizes = list(map(len, value))  # one pass in C: a sample holds ~1,000 blobs
        if sizes and (min(sizes) == 0 or max(sizes) > MAX_FRAME_BYTES):
            raise WireError("field", f"{self.kind}.{name}: a frame blob is empty or too large")
        return value

    def number(self, name: str) -> float:
        value = self._get(name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise WireError("field", f"{self.kind}.{name}: expected a number")
        return float(value)

    def counts(self, name: str, names: tuple[str, ...]) -> dict[str, int]:
        """A map from some of ``names`` to counts (integers >= 0)."""
        value = self._get(name)
        if not isinstance(value, dict) or not all(
            k in names and isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**63
            for k, v in value.items()
        ):
            raise WireError(
                "field", f"{self.kind}.{name}: expected a map from {', '.join(names)} to counts"
            )
        return value

    def keyed_counts(self, name: str) -> dict[str, int]:
        """A map from key names to counts (at most :data:`MAX_COUNTED_KEYS`)."""
        value = self._get(name)
        if (
            not isinstance(value, dict)
            or len(value) > MAX_COUNTED_KEYS
            or not all(
                isinstance(k, str) and len(k) <= 256 and isinstance(v, int)
                and not isinstance(v, bool) and 0 <= v < 2**63
                for k, v in value.items()
            )
        ):  # fmt: skip
            raise WireError("field", f"{self.kind}.{name}: expected a map from keys to counts")
        return value

    def array(self, name: str, dtype: str, shape: tuple[int | None, ...]) -> npt.NDArray[Any]:
        obj = self._get(name)
        where = f"{self.kind}.{name}"
        if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
            raise WireError("field", f"{where}: expected an array map (dtype, shape, data)")
        if obj["dtype"] != np.dtype(dtype).str:
            raise WireError(
                "dtype", f"{where}: dtype {obj['dtype']!r}, expected {np.dtype(dtype).str!r}"
            )
        got = obj["shape"]
        if (
            not isinstance(got, list)
            or len(got) != len(shape)
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in got)
            or any(want is not None and d != want for d, want in zip(got, shape, strict=True))
        ):
            raise WireError("shape", f"{where}: shape {got!r}, expected {list(shape)}")
        data = obj["data"]
        count = math.prod(got)  # Python ints: a crafted shape cannot wrap around
        if not isinstance(data, bytes) or len(data) != count * np.dtype(dtype).itemsize:
            raise WireError(
                "shape",
                f"{where}: {len(data) if isinstance(data, bytes) else '?'} bytes for shape {got}",
            )
        return np.frombuffer(data, dtype=dtype).reshape(got).copy()


def _chunk(r: _Reader) -> Chunk:
    actions = r.array("actions", "u1", (None,))
    steps = len(actions)
    if steps == 0:
        raise WireError("shape", "chunk.actions: a chunk holds at least one step")
    first_step = r.integer("first_step")
    chunk = Chunk(
        actor=r.integer("actor"), seq=r.integer("seq"), robot=r.integer("robot"),
        episode=r.integer("episode"),
        first_step=first_step, top=r.blobs("top"), fpv=r.blobs("fpv"), actions=actions,
        rewards=r.array("rewards", "<f4", (steps,)), terminal=r.array("terminal", "|b1", (steps,)),
        truncated=r.boolean("truncated"), weights_version=r.integer("weights_version", -1),
        final=r.boolean("final"), incarnation=r.integer("incarnation"), sender=r.integer("sender"),
    )  # fmt: skip
    frames = chunk.context + steps
    if len(chunk.top) != frames or len(chunk.fpv) != frames:
        raise WireError(
            "shape", f"chunk: {len(chunk.top)} top / {len(chunk.fpv)} fpv frames, expected {frames}"
        )
    if int(actions.max()) > 2:
        raise WireError("field", f"chunk.actions: action {int(actions.max())} is not 0, 1 or 2")
    if chunk.terminal[:-1].any() or (chunk.truncated and chunk.terminal[-1]):
        raise WireError("field", "chunk.terminal: only the last step may end the episode, once")
    if not np.isfinite(chunk.rewards).all():
        raise WireError("field", "chunk.rewards: not finite")
    return chunk


def _sample(r: _Reader) -> Sample:
    ids = r.array("ids", "<i8", (None,))
    rows = len(ids)
    index = r.array("index", "<i4", (rows, FRAME_STACK + 1)).astype(np.int64)
    top, fpv = r.blobs("top"), r.blobs("fpv")
    next_index = discounts = None
    if "next_index" in r.body:
        next_index = r.array("next_index", "<i4", (rows, FRAME_STACK)).astype(np.int64)
        discounts = r.array("discounts", "<f4", (rows,))
    every = index if next_index is None else np.concatenate([index, next_index], axis=1)
    if len(top) != len(fpv) or (rows and (every.min() < 0 or every.max() >= len(top))):
        raise WireError("shape", "sample: frame index out of range of the frames sent")
    versions = r.array("versions", "<i4", (rows,))
    if rows and versions.min() < -1:
        raise WireError("field", "sample.versions: a weights version is >= -1 (-1: unknown)")
    actions = r.array("actions", "u1", (rows,))
    if rows and int(actions.max()) > 2:
        raise WireError("field", f"sample.actions: action {int(actions.max())} is not 0, 1 or 2")
    rewards, weights = r.array("rewards", "<f4", (rows,)), r.array("weights", "<f4", (rows,))
    for name, values in (("rewards", rewards), ("weights", weights), ("discounts", discounts)):
        if values is not None and not np.isfinite(values).all():
            raise WireError("field", f"sample.{name}: not finite")
    return Sample(
        ids=ids, actions=actions.astype(np.int64), rewards=rewards,
        terminal=r.array("terminal", "|b1", (rows,)), index=index, top=top, fpv=fpv,
        weights=weights, next_index=next_index, discounts=discounts, versions=versions,
    )  # fmt: skip


def _priorities(r: _Reader) -> Priorities:
    ids = r.array("ids", "<i8", (None,))
    priorities = r.array("priorities", "<f4", (len(ids),))
    if not np.isfinite(priorities).all() or (priorities < 0).any():
        raise WireError("field", "priorities.priorities: must be finite and >= 0")
    return Priorities(ids, priorities)


def _sample_request(r: _Reader) -> SampleRequest:
    batch = r.integer("batch", minimum=1)
    if batch > MAX_SAMPLE_ROWS:
        raise WireError("field", f"sample_request.batch: {batch} > limit {MAX_SAMPLE_ROWS}")
    return SampleRequest(batch, r.integer("timeout_ms"), r.integer("weights_version", -1))


def _count(kind: str, name: str, n: int, low: int, high: int) -> None:
    if not low <= n <= high:
        raise WireError("shape", f"{kind}.{name}: {n} rows, expected {low} to {high}")


def _sim(r: _Reader) -> int:
    sim = r.integer("sim")
    if sim >= MAX_ENVS:
        raise WireError("field", f"{r.kind}.sim: simulator {sim}, at most {MAX_ENVS - 1}")
    return sim


def _poses(r: _Reader) -> Poses:
    poses = r.array("poses", "<f4", (None, 3))
    _count("poses", "poses", len(poses), 1, MAX_ROBOTS)
    msg = Poses(
        r.integer("actor"), r.integer("episode"), r.integer("step"), poses,
        r.array("movers", "<f4", (None, 3)), r.array("targets", "<f4", (len(poses), 2)),
        _sim(r),
    )  # fmt: skip
    _count("poses", "movers", len(msg.movers), 0, MAX_MOVERS)
    if not all(np.isfinite(a).all() for a in (msg.poses, msg.movers, msg.targets)):
        raise WireError("field", "poses: not finite")
    return msg


def _frames(r: _Reader) -> Frames:
    top = r.array("top", "u1", (None, None, None))
    _count("frames", "top", len(top), 1, MAX_ROBOTS)
    if not 1 <= min(top.shape[1:]) <= max(top.shape[1:]) <= MAX_IMAGE_PX:
        raise WireError(
            "shape", f"frames.top: images of {top.shape[1:]} px, at most {MAX_IMAGE_PX}"
        )
    return Frames(
        r.integer("actor"), r.integer("episode"), r.integer("step"), top,
        r.array("fpv", "u1", top.shape), _sim(r),
    )  # fmt: skip


def _replay_status(r: _Reader) -> ReplayStatus:
    return ReplayStatus(
        size=r.integer("size"), inserted=r.integer("inserted"), sampled=r.integer("sampled"),
        insert_per_s=r.number("insert_per_s"), sample_per_s=r.number("sample_per_s"),
        frame_bytes=r.integer("frame_bytes"), frames_held=r.integer("frames_held"),
        duplicates=r.integer("duplicates"), insert_blocked_s=r.number("insert_blocked_s"),
        sample_blocked_s=r.number("sample_blocked_s"), capacity=r.integer("capacity"),
        refused_by_reason=r.counts("refused_by_reason", REASONS),
        rejected=r.keyed_counts("rejected"),
        host=r.text("host"), address=r.text("address"),
        insert_lag_versions_mean=r.number("insert_lag_versions_mean"),
        insert_lag_versions_p95=r.number("insert_lag_versions_p95"),
        insert_lag_s_mean=r.number("insert_lag_s_mean"),
        insert_lag_s_p95=r.number("insert_lag_s_p95"), **_disk(r),
    )  # fmt: skip


def _learner_status(r: _Reader) -> LearnerStatus:
    return LearnerStatus(
        updates=r.integer("updates"), weights_version=r.integer("weights_version"),
        updates_per_s=r.number("updates_per_s"), episodes=r.integer("episodes"),
        loss=r.number("loss"), mean_q=r.number("mean_q"),
        skipped_updates=r.integer("skipped_updates"), bad_samples=r.integer("bad_samples"),
        rejected=r.keyed_counts("rejected"), host=r.text("host"), address=r.text("address"),
        precision=r.text("precision"), lag_versions_mean=r.number("lag_versions_mean"),
        lag_versions_p95=r.number("lag_versions_p95"),
        lag_s_mean=r.number("lag_s_mean"), lag_s_p95=r.number("lag_s_p95"),
        sessions_reopened=r.integer("sessions_reopened"), **_disk(r),
    )  # fmt: skip


def _disk(r: _Reader) -> dict[str, Any]:
    """A status's ``disk_full`` and ``free_bytes``."""
    return {"disk_full": r.text("disk_full"), "free_bytes": r.integer("free_bytes", minimum=-1)}


def _throttled(r: _Reader) -> Throttled:
    reason = r.text("reason")
    if reason not in THROTTLE_REASONS:
        raise WireError("field", f"throttled.reason: {reason!r} is not one of {THROTTLE_REASONS}")
    return Throttled(r.integer("actor"), r.integer("seq"), r.integer("retry_after_ms"), reason)


SENDER_STATES = ("ok", "throttled", "disk", "outage")


def _sender_state(r: _Reader) -> str:
    state = r.text("state")
    if state not in SENDER_STATES:
        raise WireError("field", f"actor_status.state: {state!r} is not one of {SENDER_STATES}")
    return state


def _actor_status(r: _Reader) -> ActorStatus:
    return ActorStatus(
        actor=r.integer("actor"), env_steps=r.integer("env_steps"),
        episodes=r.integer("episodes"), weights_version=r.integer("weights_version", minimum=-1),
        steps_per_s=r.number("steps_per_s"), chunks_sent=r.integer("chunks_sent"),
        buffered=r.integer("buffered"), resends=r.integer("resends"), state=_sender_state(r),
        waited_s=r.number("waited_s"), throttled_s=r.number("throttled_s"),
        outage_s=r.number("outage_s"), dropped=r.integer("dropped"),
        duplicates=r.integer("duplicates"), refused=r.integer("refused"),
        stale=r.integer("stale"), policy_ms_per_step=r.number("policy_ms_per_step"),
        env_ms_per_step=r.number("env_ms_per_step"),
        rejected=r.keyed_counts("rejected"), last_delivered_s=r.number("last_delivered_s"),
        host=r.text("host"), address=r.text("address"), precision=r.text("precision"),
        weights_applied_at=r.number("weights_applied_at"),
        sessions_reopened=r.integer("sessions_reopened"),
        weights_arrived_at=r.number("weights_arrived_at"), **_disk(r),
        incarnation=r.integer("incarnation"),
    )  # fmt: skip


_PARSERS: dict[str, Callable[[_Reader], Message]] = {
    "chunk": _chunk,
    "sample": _sample,
    "priorities": _priorities,
    "ack": lambda r: Ack(
        r.integer("actor"), r.integer("seq"), r.integer("stored"), r.boolean("duplicate")
    ),
    "throttled": _throttled,
    "sample_request": _sample_request,
    "replay_status": _replay_status,
    "learner_status": _learner_status,
    "actor_status": _actor_status,
    "viewer_status": lambda r: ViewerStatus(
        r.integer("drawn"),
        r.integer("dropped"),
        r.keyed_counts("rejected"),
        r.text("host"),
        r.text("address"),
    ),
    "error": lambda r: ErrorReply(r.text("reason"), r.text("message")),
    "run_config": lambda r: RunConfigText(r.text("toml"), r.text("sha256")),
    "weights": lambda r: Weights(
        r.integer("version"),
        r.integer("update"),
        r.text("variant"),
        r.data("tensors"),
        r.integer("incarnation"),
    ),
    "episode": lambda r: EpisodeEnd(
        r.integer("actor"),
        r.integer("episode"),
        r.integer("robots"),
        r.number("score"),
        r.boolean("success"),
        r.integer("collisions"),
        r.integer("steps"),
        r.integer("global_step"),
        _sim(r),
    ),
    "poses": _poses,
    "frames": _frames,
}


def _unpack(data: bytes) -> dict[str, Any]:
    """The map of a message of this schema version, not yet validated field by field."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{len(data)} bytes > limit {MAX_MESSAGE_BYTES}")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise WireError("malformed", f"not a msgpack message ({exc.__class__.__name__})") from exc
    if not isinstance(body, dict):
        raise WireError("malformed", "a message is a msgpack map")
    if body.get("v") != SCHEMA_VERSION:
        raise WireError(
            "version", f"schema version {body.get('v')!r}, this build speaks {SCHEMA_VERSION}"
        )
    return body


def decode(data: bytes, expected: type[M]) -> M:
    """Validate ``data`` as a message of type ``expected``; raise :class:`WireError` if not."""
    body = _unpack(data)
    kind = body.get("kind")
    want = KIND_OF[expected]
    if kind != want:
        raise WireError("kind", f"kind {kind!r}, expected {want!r}")
    msg = _PARSERS[want](_Reader(body, want))
    assert isinstance(msg, expected)
    return msg


STATUS_TYPES = {KIND_OF[t]: t for t in (ReplayStatus, LearnerStatus, ActorStatus, ViewerStatus)}


def decode_status(data: bytes) -> Status:
    """Validate ``data`` as the status of any service (a reply on ``status/**``); raise
    :class:`WireError` if it is not one.

    Example::

        msg = decode_status(reply.ok.payload.to_bytes())
        if isinstance(msg, ActorStatus):
            print(msg.actor, msg.env_steps)
    """
    body = _unpack(data)
    kind = body.get("kind")
    if not isinstance(kind, str) or kind not in STATUS_TYPES:
        raise WireError("kind", f"kind {kind!r}, expected one of {', '.join(STATUS_TYPES)}")
    msg = _PARSERS[kind](_Reader(body, kind))
    assert isinstance(msg, ReplayStatus | LearnerStatus | ActorStatus | ViewerStatus)
    return msg
