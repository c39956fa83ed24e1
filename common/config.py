"""Run configuration: typed, frozen dataclasses, one per TOML section.

Precedence, lowest first: the defaults below < a TOML file (``--config FILE`` or ``--preset NAME``)
< ``--set section.key=value`` flags. An unknown section or key, a value of the wrong type or one
out of range is a :class:`ConfigError` that names the key and where it came from. Every field
carries its documentation (``help``) so that ``tfd config show`` prints a commented file.

Units live in field names (``_m`` metres, ``_deg`` degrees, ``_steps``, ``_transitions``).
Defaults are the paper's numbers, or our choice where the paper gives none: docs/paper.md lists
which is which, section by section.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeVar, cast, get_args, get_origin, get_type_hints
from urllib.parse import quote

from common.framestack import FRAME_STACK

T = TypeVar("T")

PRESETS_PACKAGE = "common"
PRESETS_DIR = "presets"
MAX_ROBOTS = 8


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key and its source."""

    def __init__(self, message: str, key: str | None = None, related: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.key = key
        self.related = related  # other keys the rule ties ``key`` to


def knob(default: T, help: str) -> T:
    """A dataclass field with a default and the documentation shown by ``tfd config show``."""
    return field(default=default, metadata={"help": help})


def _check_value(value: Any, kind: Any, key: str) -> Any:
    """Return ``value`` as type ``kind`` (int widens to float) or raise naming ``key``."""
    origin = get_origin(kind)
    if origin is Literal:
        allowed = get_args(kind)
        if value not in allowed:
            choices = ", ".join(repr(a) for a in allowed)
            raise ConfigError(f"{key}: {value!r} is not one of {choices}", key)
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}", key)
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}", key)
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}", key)
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}", key)
        return value
    raise TypeError(f"{key}: unsupported config field type {kind!r}")  # a bug in this module


class Section:
    """Base of every section: checks field types on construction (also for keyword use)."""

    section_name = ""

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            key = f"{self.section_name}.{f.name}"
            checked = _check_value(getattr(self, f.name), hints[f.name], key)
            object.__setattr__(self, f.name, checked)
        self.validate()

    def validate(self) -> None:
        """Range checks of a section; raise :class:`ConfigError` naming the key."""

    def _require(self, ok: bool, name: str, rule: str, related: tuple[str, ...] = ()) -> None:
        """Raise naming ``name`` unless ``ok``; ``related``: the other fields of this section
        the rule ties it to (the error then blames whichever of them was set last)."""
        if not ok:
            key = f"{self.section_name}.{name}"
            keys = tuple(f"{self.section_name}.{r}" for r in related)
            raise ConfigError(f"{key} must be {rule}, got {getattr(self, name)!r}", key, keys)


@dataclass(frozen=True)
class RunConfig(Section):
    """Where a run keeps its record (``runs/<name>/``)."""

    section_name = "run"
    name: str = knob("default", "Run name: the folder under root_dir and the Zenoh namespace.")
    root_dir: str = knob("runs", "Folder holding one sub-folder per run.")
    progress_s: float = knob(
        5.0,
        "Seconds between the progress lines of `tfd up` and `tfd join` in the foreground, and "
        "between redraws of `tfd status --watch`: each is one status ask of every service, so "
        "a shorter period asks them more often (--quiet turns the line off).",
    )
    min_free_bytes: int = knob(
        2 * 1024**3, "`tfd up` warns at start when the run folder's disk has less free space "
        "than this (a full disk stops the writes, not the services: tfd status says disk_full).",
    )  # fmt: skip

    def validate(self) -> None:
        ok = bool(self.name) and all(c.isalnum() or c in "-_" for c in self.name)
        self._require(ok, "name", "letters, digits, '-' or '_'")
        self._require(self.progress_s >= 0.5, "progress_s", ">= 0.5")
        self._require(self.min_free_bytes >= 0, "min_free_bytes", ">= 0")


@dataclass(frozen=True)
class WorldConfig(Section):
    """The simulated arena, episode end and observation of docs/paper.md §1-3."""

    section_name = "world"
    num_robots: int = knob(2, "Robots in the arena, and as many targets (1-8).")
    seed: int = knob(0, "Seed of the episode stream: start poses and moving obstacles.")
    scene_seed: int = knob(0, "Seed that places rock heaps, plants, stains and targets.")
    arena_side_m: float = knob(10.0, "Side of the square floor inside the walls.")
    wall_height_m: float = knob(0.5, "Height of the rock walls around the floor.")
    wall_thickness_m: float = knob(0.25, "Thickness of the rock walls.")
    num_rock_heaps: int = knob(6, "Static rock heaps of assorted shapes.")
    num_plants: int = knob(4, "Static plants (trunk and crown).")
    num_moving_obstacles: int = knob(2, "Obstacles moving in straight lines, bouncing off.")
    moving_obstacle_step_m: float = knob(0.05, "Distance a moving obstacle travels per step.")
    num_stains: int = knob(8, "Dark ground stains: visual distractors without collision.")
    obstacle_clearance_m: float = knob(
        0.8, "Least free gap between static obstacles, targets and walls, so robots can pass."
    )
    target_side_m: float = knob(0.6, "Side of a target's square footprint (r_p is half of it).")
    target_height_m: float = knob(
        0.2, "Height of a target block; lower than a robot so a robot on a target stays visible."
    )
    redraw_targets_each_episode: bool = knob(
        False, "Draw new target positions at every reset instead of keeping the scene's."
    )
    robot_length_m: float = knob(0.5, "Robot footprint length (r_v is half of it).")
    robot_width_m: float = knob(0.35, "Robot footprint width.")
    forward_step_m: float = knob(0.15, "Distance of the 'forward' action.")
    turn_step_deg: float = knob(15.0, "Rotation of the 'left' and 'right' actions.")
    max_steps: int = knob(1000, "Step limit of an episode (a truncation: it still bootstraps).")
    max_collisions: int = knob(5, "Collisions of all robots together that end an episode.")
    image_px: int = knob(64, "Side of the grayscale frames the network sees.")
    top_render_px: int = knob(128, "Side of the rendered top view T, before cropping.")
    top_crop_scale: float = knob(1.1, "Side w of the robot-centred crop, as a multiple of T's.")
    fpv_fov_deg: float = knob(60.0, "Vertical field of view of the first-person camera.")
    fpv_height_m: float = knob(0.3, "Height of the first-person camera above the floor.")
    fpv_far_m: float = knob(16.0, "Far clipping distance of the first-person camera.")
    frame_stack: int = knob(
        FRAME_STACK, "Frames per stacked state (the env itself returns single frames)."
    )

    def validate(self) -> None:
        self._require(
            1 <= self.num_robots <= MAX_ROBOTS, "num_robots", f"between 1 and {MAX_ROBOTS}"
        )
        for name in ("num_rock_heaps", "num_plants", "num_moving_obstacles", "num_stains"):
            self._require(getattr(self, name) >= 0, name, ">= 0")
        positive = (
            "arena_side_m wall_height_m wall_thickness_m target_side_m target_height_m "
            "robot_length_m robot_width_m forward_step_m turn_step_deg max_steps max_collisions "
            "image_px top_render_px fpv_fov_deg fpv_height_m fpv_far_m frame_stack"
        )
        for name in positive.split():
            self._require(getattr(self, name) > 0, name, "> 0")
        self._require(self.moving_obstacle_step_m >= 0, "moving_obstacle_step_m", ">= 0")
        self._require(self.obstacle_clearance_m >= 0, "obstacle_clearance_m", ">= 0")
        self._require(self.top_crop_scale >= 1.0, "top_crop_scale", ">= 1.0")
        self._require(self.fpv_fov_deg < 180, "fpv_fov_deg", "< 180")
        self._require(
            self.robot_width_m <= self.robot_length_m, "robot_width_m", "<= robot_length_m"
        )
        self._require(
            self.frame_stack == FRAME_STACK,
            "frame_stack",
            f"{FRAME_STACK} (the paper's, and the wire's)",
        )

    @property
    def target_radius_m(self) -> float:
        """``r_p``: half the target side."""
        return self.target_side_m / 2

    @property
    def robot_radius_m(self) -> float:
        """``r_v``: half the robot length."""
        return self.robot_length_m / 2


@dataclass(frozen=True)
class RewardConfig(Section):
    """Reward rules of docs/paper.md §2 (paper §3 and §4.2)."""

    section_name = "reward"
    free_step: float = knob(0.03, "r_h of a step without collision, not at a target.")
    obstacle_collision: float = knob(-3.0, "r_h of a collision with a wall or an obstacle.")
    robot_collision: float = knob(-5.0, "r_h of a collision with another robot (wins over -3).")
    success_threshold: float = knob(0.7, "Every robot's r_h above this ends the episode: success.")
    success_bonus: float = knob(120.0, "Added to every robot's r_h on success.")
    mix_p: float = knob(0.7, "p in r = p * r_h + (1 - p) * r_t.")
    t_max_steps: int = knob(200, "t_max in r_t = 1 - t / t_max.")

    def validate(self) -> None:
        self._require(0.0 <= self.mix_p <= 1.0, "mix_p", "between 0 and 1")
        self._require(self.t_max_steps > 0, "t_max_steps", "> 0")


@dataclass(frozen=True)
class ReplayConfig(Section):
    """Experience replay D (docs/paper.md §5; prioritised sampling §7) and the replay service."""

    section_name = "replay"
    capacity_transitions: int = knob(400_000, "Transitions kept; the oldest are evicted first.")
    min_size_transitions: int = knob(50_000, "Transitions stored before learning starts.")
    codec: Literal["lz4", "zstd"] = knob(
        "zstd", "Frame compression: zstd makes the smaller blobs, lz4 the faster ones to "
        "compress and decompress (tfd bench replay measures both).",
    )  # fmt: skip
    sampler: Literal["uniform", "prioritized"] = knob(
        "uniform", "'uniform' (the paper) or proportional prioritised replay."
    )
    priority_alpha: float = knob(0.6, "Prioritised replay: priority exponent alpha.")
    priority_beta: float = knob(0.4, "Prioritised replay: importance-weight exponent beta.")
    priority_eps: float = knob(1e-3, "Prioritised replay: added to |TD error|.")
    samples_per_insert: float = knob(
        0.0,
        "Rate limiter target of sampled per inserted transitions; 0 means batch_size x "
        "updates_per_env_step / num_robots (the local trainer's ratio; Algorithm 1 makes one "
        "update per environment step); negative turns it off.",
    )
    rate_error_buffer: float = knob(
        3200.0, "Rate limiter tolerance, in sampled transitions either side of the target."
    )
    snapshot_interval_s: float = knob(300.0, "Seconds between snapshots (and one on SIGTERM).")
    log_enabled: bool = knob(
        True, "Append every accepted chunk to the log (runs/<run>/replay/) before acknowledging "
        "it, so a crash loses nothing acknowledged; off, a crash loses what came after the last "
        "snapshot.",
    )  # fmt: skip
    fsync: Literal["always", "interval", "never"] = knob(
        "interval", "When the log is fsynced: 'always' before each acknowledgement, 'interval' "
        "every fsync_interval_s (a power loss takes at most that much), 'never' (the OS decides). "
        "A written record survives a crash of the replay in every mode.",
    )  # fmt: skip
    fsync_interval_s: float = knob(1.0, "Seconds between log fsyncs when fsync = 'interval'.")
    log_recovery: Literal["strict", "keep-before-damage"] = knob(
        "strict", "A log record damaged in the middle of a segment: 'strict' stops the start "
        "(the replay names the file and offset; tfd up --start-empty sets everything aside), "
        "'keep-before-damage' restores every record before the damage, moves the damaged "
        "segment and the later ones aside and says what is lost.",
    )  # fmt: skip
    snapshot_log_bytes: int = knob(
        512 * 1024 * 1024, "A snapshot also starts once the log holds this many bytes since the "
        "last one; bounds the log's disk use and its replay at start (0: by time only).",
    )  # fmt: skip
    stats_interval_s: float = knob(2.0, "Seconds between published stats.")
    throttle_reply_s: float = knob(
        0.25, "Longest an insert waits for the rate limiter before the replay answers "
        "'throttled, retry after t' (never silence: the actor must not mistake it for an outage).",
    )  # fmt: skip

    max_actor_id: int = knob(
        1023, "Highest actor id whose chunks are accepted (a bound on the streams peers open)."
    )
    stream_idle_s: float = knob(
        600.0,
        "An actor stream (actor, incarnation, robot) with no chunk for this long is closed and "
        "its frames freed; a later chunk reopens it from its own context frames.",
    )
    queue_limit: int = knob(
        256,
        "Requests of each kind (insert, sample, priorities, status) waiting for a worker; "
        "beyond it a new one is refused with a reply (inserts: the actor sends it again).",
    )

    def validate(self) -> None:
        self._require(self.capacity_transitions > 0, "capacity_transitions", "> 0")
        self._require(self.max_actor_id >= 0, "max_actor_id", ">= 0")
        self._require(self.stream_idle_s > 0, "stream_idle_s", "> 0")
        self._require(self.queue_limit >= 1, "queue_limit", ">= 1")
        self._require(self.throttle_reply_s >= 0, "throttle_reply_s", ">= 0")
        self._require(self.rate_error_buffer > 0, "rate_error_buffer", "> 0")
        self._require(self.snapshot_interval_s > 0, "snapshot_interval_s", "> 0")
        self._require(self.fsync_interval_s > 0, "fsync_interval_s", "> 0")
        self._require(self.snapshot_log_bytes >= 0, "snapshot_log_bytes", ">= 0")
        self._require(self.stats_interval_s > 0, "stats_interval_s", "> 0")
        self._require(
            0 < self.min_size_transitions <= self.capacity_transitions,
            "min_size_transitions",
            f"between 1 and capacity_transitions ({self.capacity_transitions})",
            related=("capacity_transitions",),
        )


@dataclass(frozen=True)
class LearnerConfig(Section):
    """The update of docs/paper.md §4-5."""

    section_name = "learner"
    variant: Literal["tfdueling", "tfddqn", "tfdqn", "tdueling", "fdueling"] = knob(
        "tfdueling", "Network and target: the five variants of docs/paper.md §4."
    )
    batch_size: int = knob(32, "Mini-batch size, sampled uniformly.")
    gamma: float = knob(0.99, "Discount factor.")
    learning_rate: float = knob(1e-4, "Adam learning rate.")
    loss: Literal["squared", "huber"] = knob(
        "squared", "TD loss: the paper's squared error, or Huber."
    )
    target_sync_updates: int = knob(
        10_000, "Updates between copies of the online net to the target."
    )
    n_step: int = knob(1, "n of n-step returns (1 reproduces the paper).")
    updates_per_env_step: float = knob(
        1.0, "Gradient updates per environment step of all robots (Algorithm 1: 1)."
    )
    max_grad_norm: float = knob(0.0, "Clip the gradient norm to this; 0 turns clipping off.")
    device: str = knob("cpu", "Torch device of the learner: 'cpu' or 'cuda'.")
    channels_last: bool = knob(True, "On CPU, keep weights and inputs in channels_last layout.")
    precision: Literal["auto", "fp32", "bf16"] = knob(
        "auto", "'bf16': bfloat16 autocast of the forward passes (fp32 weights and loss); "
        "'auto': time a few updates of each on the device at start and keep the faster.",
    )  # fmt: skip
    seed: int = knob(0, "Seed of the network initialisation and of sampling.")
    checkpoint_interval_s: float = knob(300.0, "Seconds between checkpoints (and one at the end).")
    publish_every_updates: int = knob(100, "Updates between weight publications to the actors.")
    prefetch_depth: int = knob(2, "Sample queries the learner keeps in flight.")
    prefetch_nice: int = knob(
        10, "How much lower the CPU priority (nice value) of the threads that decode samples "
        "into tensors is than the update's: on a busy host they take what the update leaves "
        "(0: the same priority).",
    )  # fmt: skip
    batches_per_request: int = knob(
        8, "Mini-batches fetched by one sample query: Zenoh's cost per query (thread hand-offs, "
        "system calls) outweighs its cost per byte, so fewer, larger replies sample faster.",
    )  # fmt: skip
    max_bad_updates: int = knob(
        100, "Consecutive updates with a non-finite loss or gradient (each skipped, weights "
        "unchanged) after which the learner stops, keeping its last good checkpoint.",
    )  # fmt: skip
    augment: Literal["off", "shift"] = knob(
        "off", "'shift': random-shift augmentation of the training frames (DrQ): each stream of "
        "each sampled row is padded by augment_pad_px with its edge pixels and cropped back at "
        "one random offset, the same for its stacked frames, drawn anew for s and s'; never "
        "when acting. 'off': the paper's frames.",
    )  # fmt: skip
    augment_pad_px: int = knob(
        4, "Largest shift of augment = 'shift', in pixels each way (4: DrQ's on 84 px frames)."
    )
    target_tau: float = knob(
        0.0, "Soft (Polyak) target: after every update target += tau x (online - target). "
        "0: the paper's hard copy every target_sync_updates.",
    )  # fmt: skip
    reset_every_updates: int = knob(
        0, "Shrink-and-perturb reset every this many updates: each online weight becomes "
        "reset_shrink x itself + (1 - reset_shrink) x a fresh initialisation's (0: never).",
    )  # fmt: skip
    reset_shrink: float = knob(
        0.8, "The share of its trained value a weight keeps at a reset (1: no reset at all)."
    )

    def validate(self) -> None:
        self._require(self.batch_size > 0, "batch_size", "> 0")
        self._require(0.0 <= self.gamma <= 1.0, "gamma", "between 0 and 1")
        self._require(self.learning_rate > 0, "learning_rate", "> 0")
        self._require(self.target_sync_updates > 0, "target_sync_updates", "> 0")
        self._require(self.n_step >= 1, "n_step", ">= 1")
        self._require(self.updates_per_env_step > 0, "updates_per_env_step", "> 0")
        self._require(self.max_grad_norm >= 0, "max_grad_norm", ">= 0")
        self._require(self.checkpoint_interval_s > 0, "checkpoint_interval_s", "> 0")
        self._require(self.prefetch_depth >= 1, "prefetch_depth", ">= 1")
        self._require(0 <= self.prefetch_nice <= 19, "prefetch_nice", "between 0 and 19")
        self._require(self.publish_every_updates >= 1, "publish_every_updates", ">= 1")
        self._require(self.batches_per_request >= 1, "batches_per_request", ">= 1")
        self._require(self.max_bad_updates >= 1, "max_bad_updates", ">= 1")
        self._require(self.augment_pad_px >= 1, "augment_pad_px", ">= 1")
        self._require(0.0 <= self.target_tau <= 1.0, "target_tau", "between 0 and 1")
        self._require(self.reset_every_updates >= 0, "reset_every_updates", ">= 0")
        self._require(0.0 <= self.reset_shrink <= 1.0, "reset_shrink", "between 0 and 1")
        self._require(self.device.split(":")[0] in ("cpu", "cuda"), "device", "'cpu' or 'cuda[:N]'")


@dataclass(frozen=True)
class ExplorationConfig(Section):
    """epsilon-greedy exploration (docs/paper.md §5, §7)."""

    section_name = "exploration"
    schedule: Literal["linear", "apex"] = knob(
        "linear", "'linear': the paper's global schedule; 'apex': per-actor constants."
    )
    epsilon_start: float = knob(1.0, "epsilon at global step 0.")
    epsilon_end: float = knob(0.1, "epsilon after the decay.")
    epsilon_decay_steps: int = knob(800_000, "Global environment steps of the linear decay.")
    eval_epsilon: float = knob(0.01, "epsilon of the test protocol.")

    def validate(self) -> None:
        for name in ("epsilon_start", "epsilon_end", "eval_epsilon"):
            self._require(0.0 <= getattr(self, name) <= 1.0, name, "between 0 and 1")
        self._require(self.epsilon_decay_steps > 0, "epsilon_decay_steps", "> 0")


@dataclass(frozen=True)
class ActorConfig(Section):
    """An actor service: ``envs`` simulators and a copy of the network on ``device``."""

    section_name = "actor"
    actors: int = knob(1, "Actors in the run (for the Ape-X epsilon ladder).")
    chunk_steps: int = knob(32, "Steps of one robot per experience chunk sent to the replay.")
    max_inflight_chunks: int = knob(
        1, "Chunks an actor may run ahead of what the replay has accepted: under back-pressure "
        "it waits for the rate limiter, so experience reaches the replay fresh.",
    )  # fmt: skip
    outage_buffer_chunks: int = knob(
        256, "Chunks kept for resending while the replay does not answer; past this the oldest "
        "unsent ones are dropped (counted).",
    )  # fmt: skip
    outage_buffer_s: float = knob(
        120.0, "Age past which unsent chunks are dropped while the replay does not answer."
    )
    retry_s: float = knob(1.0, "Wait before resending after the replay did not answer.")
    torch_threads: int = knob(1, "Torch threads of the actor's policy (one core per actor).")
    step_nice: int = knob(
        10, "How much lower the step loop's CPU priority (its nice value, and that of the "
        "simulators' process with overlap) is than the rest of the actor's: on a busy host, "
        "applying weights, sending chunks, and the learner and the replay if they share it, "
        "go first (0: the same priority).",
    )  # fmt: skip
    envs: int = knob(
        8, "Simulators one actor steps, its policy acting for all their robots in one forward: "
        "a larger batch costs less per robot, and each simulator adds its own memory (tfd "
        "bench e2e --envs measures the rates).",
    )  # fmt: skip
    overlap: Literal["auto", "on", "off"] = knob(
        "auto", "Step the simulators in a process of their own, half of them while the policy "
        "runs for the other half, so a step costs about the larger of the two instead of their "
        "sum ('auto': on where the actor's CPU affinity has 2+ cores; never with one "
        "simulator).",
    )  # fmt: skip
    device: str = knob("cpu", "Torch device of the actor's policy forward: 'cpu' or 'cuda[:N]'.")
    precision: Literal["auto", "fp32", "bf16"] = knob(
        "auto", "The policy forward's precision; 'auto': time each at start, keep the faster "
        "(bf16 while within 1.25x of fp32: a bf16 actor takes weights of half the bytes).",
    )  # fmt: skip
    compile: Literal["auto", "on", "off"] = knob(
        "auto", "Compile the policy forward with torch.compile (inductor) at start, for each "
        "batch size it runs ('auto': then time it against the eager forward and keep the "
        "faster). Where compiling fails, e.g. without a C++ compiler, 'auto' runs eagerly "
        "with a warning and 'on' is a configuration error.",
    )  # fmt: skip
    drain_s: float = knob(
        5.0, "On stop, how long the actor still tries to deliver its buffered chunks."
    )
    spool_max_bytes: int = knob(
        256 * 1024 * 1024, "Undelivered chunks an earlier run left in the spool that a start "
        "sends first (they wait on disk, never dropped by the outage buffer); past this the "
        "oldest are dropped (counted).",
    )  # fmt: skip
    image_period_s: float = knob(
        1.0, "Seconds between observation images sent to the viewer (0: never)."
    )

    def validate(self) -> None:
        self._require(self.actors >= 1, "actors", ">= 1")
        self._require(self.chunk_steps >= 1, "chunk_steps", ">= 1")
        self._require(self.max_inflight_chunks >= 1, "max_inflight_chunks", ">= 1")
        self._require(self.outage_buffer_chunks >= 1, "outage_buffer_chunks", ">= 1")
        self._require(self.outage_buffer_s > 0, "outage_buffer_s", "> 0")
        self._require(self.retry_s > 0, "retry_s", "> 0")
        self._require(self.torch_threads >= 1, "torch_threads", ">= 1")
        self._require(0 <= self.step_nice <= 19, "step_nice", "between 0 and 19")
        self._require(1 <= self.envs <= 64, "envs", "between 1 and 64")
        self._require(self.device.split(":")[0] in ("cpu", "cuda"), "device", "'cpu' or 'cuda[:N]'")
        self._require(self.drain_s >= 0, "drain_s", ">= 0")
        self._require(self.spool_max_bytes >= 0, "spool_max_bytes", ">= 0")
        self._require(self.image_period_s >= 0, "image_period_s", ">= 0")


@dataclass(frozen=True)
class NetworkConfig(Section):
    """How a service joins the Zenoh network (see docs/operations.md, "Security").

    Closed by default: the router listens on loopback, every other service is a client of it
    with no listening port, and scouting (multicast, gossip) is off. A listening endpoint beyond
    loopback needs TLS and authentication (``auth_dir``) or ``insecure``."""

    section_name = "network"
    mode: Literal["client", "peer"] = knob(
        "client",
        "Zenoh mode of a service: client (through the router, no listening port) or peer "
        "(listens on network.listen, e.g. a replay used without a router).",
    )
    connect: str = knob(
        "",
        "Comma-separated endpoints to connect to; empty: the Zenoh file's, else the router's "
        "tcp/127.0.0.1:7447.",
    )
    listen: str = knob(
        "",
        "Comma-separated endpoints to listen on: the router's (empty: the Zenoh file's, else "
        "tcp/127.0.0.1:7447), or a peer's (empty: none).",
    )
    multicast_scouting: bool = knob(False, "Find peers by multicast (off: give endpoints).")
    timeout_s: float = knob(10.0, "How long a request (insert, sample) waits for its reply.")
    auth_dir: str = knob(
        "",
        "Folder written by `tfd auth init`: each service logs in with its role's Zenoh file "
        "(TLS, user/password; the router's holds the access control).",
    )
    zenoh_config: str = knob(
        "",
        "A Zenoh JSON5 config file every session starts from (overrides auth_dir's); mode, "
        "connect, listen and scouting above are written over it.",
    )
    insecure: bool = knob(
        False,
        "Allow listening beyond loopback without TLS and authentication (logs a warning).",
    )

    def validate(self) -> None:
        self._require(self.timeout_s > 0, "timeout_s", "> 0")
        for name in ("zenoh_config", "auth_dir"):
            path, key = getattr(self, name), f"network.{name}"
            if name == "zenoh_config" and path and not Path(path).is_file():
                raise ConfigError(f"{key}: no such file {path!r}", key)
            if name == "auth_dir" and path and not Path(path).is_dir():
                raise ConfigError(f"{key}: no such folder {path!r} (make one: tfd auth init)", key)


@dataclass(frozen=True)
class ViewerConfig(Section):
    """The Rerun viewer service (``tfd viewer``, started by ``tfd up``)."""

    section_name = "viewer"
    enabled: bool = knob(True, "Whether `tfd up` starts the viewer.")
    host: str = knob("127.0.0.1", "Address the web viewer and its data port listen on.")
    web_port: int = knob(9090, "HTTP port of the Rerun web viewer page.")
    grpc_port: int = knob(9876, "Port the browser reads the data from (Rerun gRPC).")
    memory_limit: str = knob(
        "1GiB", "Data the viewer keeps for the browser; older data is dropped beyond it."
    )
    pose_hz: float = knob(
        10.0, "Most pose updates drawn per actor per second (trajectories keep every step)."
    )
    poll_s: float = knob(2.0, "Seconds between reads of the services' figures for the plots.")
    queue_messages: int = knob(
        10_000, "Telemetry messages waiting to be drawn; beyond it new ones are dropped."
    )

    def validate(self) -> None:
        for name in ("web_port", "grpc_port"):
            self._require(1 <= getattr(self, name) <= 65535, name, "a port number")
        self._require(self.web_port != self.grpc_port, "grpc_port", "different from web_port")
        self._require(self.pose_hz > 0, "pose_hz", "> 0")
        self._require(self.poll_s > 0, "poll_s", "> 0")
        self._require(self.queue_messages >= 1, "queue_messages", ">= 1")

    @property
    def data_url(self) -> str:
        """Where the browser reads the data from (Rerun's gRPC proxy)."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The address a person opens: the web viewer page, told where the data is."""
        return f"http://{self.host}:{self.web_port}/?url={quote(self.data_url, safe=':/')}"


@dataclass(frozen=True)
class RayConfig(Section):
    """Where ``tfd ray up`` places each service on a Ray cluster (see docs/operations.md, "On a
    Ray cluster"): Ray's resources per service, so the scheduler puts them where they fit."""

    section_name = "ray"
    run_folder_resource: str = knob(
        "tfd_run_folder",
        "Custom Ray resource of the node that holds the run folder (ray start --resources): "
        "the router, the replay and the viewer run there, so the replay's disk outlives its "
        "restarts.",
    )
    router_port: int = knob(7447, "Port the router listens on, on its node's Ray address.")
    router_host: str = knob(
        "",
        "Name or address the services reach the router at, one its certificate names (a "
        "Kubernetes Service's DNS name); empty: the router's node address.",
    )
    learner_with_run_folder: bool = knob(
        True,
        "The learner runs on the run folder's node too, so a restarted learner finds its "
        "checkpoint; false: on any node with its CPUs (and GPU), run.root_dir then shared.",
    )
    actor_cpus: float = knob(1.0, "Ray CPUs each actor asks for (actors spread across nodes).")
    learner_cpus: float = knob(1.0, "Ray CPUs the learner asks for (and one GPU on cuda).")
    replay_cpus: float = knob(1.0, "Ray CPUs the replay asks for.")
    router_cpus: float = knob(0.0, "Ray CPUs the router (and the viewer) ask for.")

    def validate(self) -> None:
        name = self.run_folder_resource
        ok = bool(name) and all(c.isalnum() or c in "_-" for c in name)
        self._require(ok, "run_folder_resource", "letters, digits, '_' or '-'")
        self._require(1 <= self.router_port <= 65535, "router_port", "a port number")
        for key in ("actor_cpus", "learner_cpus", "replay_cpus", "router_cpus"):
            self._require(getattr(self, key) >= 0, key, ">= 0")


@dataclass(frozen=True)
class Config:
    """The whole configuration of a run, one attribute per TOML section."""

    run: RunConfig = field(default_factory=RunConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    ray: RayConfig = field(default_factory=RayConfig)


def section_types() -> dict[str, type[Section]]:
    """Section name -> dataclass, in file order."""
    hints = get_type_hints(Config)
    return {f.name: hints[f.name] for f in dataclasses.fields(Config)}


def preset_names() -> list[str]:
    """Names of the presets shipped inside the package."""
    folder = resources.files(PRESETS_PACKAGE) / PRESETS_DIR
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def _read_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc


def read_preset_text(name: str) -> str:
    """The TOML text of a shipped preset."""
    if name not in preset_names():
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(preset_names())}")
    path = resources.files(PRESETS_PACKAGE) / PRESETS_DIR / f"{name}.toml"
    return path.read_text(encoding="utf-8")


def read_preset(name: str) -> dict[str, Any]:
    """The raw table of a shipped preset."""
    return _read_toml(read_preset_text(name), f"preset {name}")


def read_file(path: Path) -> dict[str, Any]:
    """The raw table of a TOML file given with ``--config``."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from exc
    return _read_toml(text, str(path))


def parse_override(item: str) -> tuple[str, str, Any]:
    """Split ``section.key=value``; the value is read as TOML, else taken as a bare string."""
    dotted, sep, raw = item.partition("=")
    section, dot, key = dotted.strip().partition(".")
    if not sep or not dot or not section or not key:
        raise ConfigError(f"--set {item!r}: expected section.key=value, e.g. world.num_robots=3")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def _merge(
    layers: Sequence[tuple[str, Mapping[str, Any]]],
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Merge tables in order; returns values per section and the source of every key."""
    sections = section_types()
    values: dict[str, dict[str, Any]] = {name: {} for name in sections}
    sources: dict[str, str] = {}  # in the order the keys were last set (see _blame)
    for source, table in layers:
        for section, body in table.items():
            if section not in sections:
                known = ", ".join(sections)
                raise ConfigError(f"{source}: unknown section [{section}]; known: {known}")
            if not isinstance(body, Mapping):
                raise ConfigError(f"{source}: [{section}] must be a table, got {body!r}")
            names = {f.name for f in dataclasses.fields(cast(Any, sections[section]))}
            for key, value in body.items():
                if key not in names:
                    raise ConfigError(
                        f"{source}: unknown key {section}.{key}; known: {', '.join(sorted(names))}"
                    )
                values[section][key] = value
                sources.pop(f"{section}.{key}", None)
                sources[f"{section}.{key}"] = source
    return values, sources


def from_layers(layers: Sequence[tuple[str, Mapping[str, Any]]]) -> Config:
    """A :class:`Config` from (source, table) layers, later layers winning."""
    values, sources = _merge(layers)
    built: dict[str, Section] = {}
    for name, kind in section_types().items():
        try:
            built[name] = kind(**values[name])
        except ConfigError as exc:
            raise _blame(exc, sources) from None
    config = Config(**built)  # type: ignore[arg-type]
    _check_across(config, sources)
    return config


def _check_across(config: Config, sources: dict[str, str]) -> None:
    """Rules that tie keys of different sections together."""
    replay, network, learner = config.replay, config.network, config.learner
    if replay.throttle_reply_s * 2 > network.timeout_s:
        _refuse(
            "replay.throttle_reply_s", "network.timeout_s", sources,
            f"must be at most half of network.timeout_s ({network.timeout_s:g} s), "
            f"got {replay.throttle_reply_s:g}",
        )  # fmt: skip
    rows = learner.batch_size * learner.batches_per_request
    if replay.samples_per_insert >= 0 and replay.rate_error_buffer < 2 * rows:
        _refuse(
            "replay.rate_error_buffer", "learner.batches_per_request", sources,
            f"must be at least 2 x learner.batch_size x learner.batches_per_request = "
            f"{2 * rows}, got {replay.rate_error_buffer:g}",
        )  # fmt: skip


def _refuse(key: str, other: str, sources: dict[str, str], rule: str) -> None:
    """A cross-section rule broken: name where ``key`` (or ``other``) was set."""
    raise _blame(ConfigError(f"{key} {rule}", key, (other,)), sources)


def _blame(exc: ConfigError, sources: dict[str, str]) -> ConfigError:
    """``exc`` with where it came from: of the keys its rule ties together, the one set last
    (a ``--set`` over a preset), so the message names the key the user set and where; the
    rule's own key when none of them was set."""
    keys = [k for k in (exc.key, *exc.related) if k]
    order = list(sources)
    set_keys = [k for k in keys if k in sources]
    if not set_keys:
        return ConfigError(str(exc), exc.key)
    blamed = max(set_keys, key=order.index)
    where = sources[blamed]
    if blamed == exc.key:
        return ConfigError(f"{where}: {exc}", blamed)
    return ConfigError(f"{where}: {blamed} breaks a rule: {exc}", blamed)


def load(
    preset: str | None = None,
    config_file: Path | None = None,
    overrides: Sequence[str] = (),
) -> Config:
    """Resolve defaults < preset or file < ``--set`` overrides into one :class:`Config`."""
    if preset is not None and config_file is not None:
        raise ConfigError("give --preset or --config, not both")
    layers: list[tuple[str, Mapping[str, Any]]] = []
    if preset is not None:
        layers.append((f"preset {preset}", read_preset(preset)))
    if config_file is not None:
        layers.append((str(config_file), read_file(config_file)))
    for item in overrides:
        section, key, value = parse_override(item)
        layers.append((f"--set {item}", {section: {key: value}}))
    return from_layers(layers)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def to_toml(config: Config, comments: bool = True) -> str:
    """The resolved configuration as TOML; with ``comments`` each key carries its help line."""
    lines: list[str] = []
    for name in section_types():
        section = getattr(config, name)
        if lines:
            lines.append("")
        lines.append(f"[{name}]")
        for f in dataclasses.fields(section):
            if comments:
                lines.append(f"# {f.metadata['help']}")
            lines.append(f"{f.name} = {_toml_value(getattr(section, f.name))}")
    return "\n".join(lines) + "\n"
