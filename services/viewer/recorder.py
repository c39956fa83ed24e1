"""Drawing a run in Rerun from telemetry messages: no sockets, no threads; fed by the viewer
node (from Zenoh) and by ``tfd eval --record`` (directly).

Entity tree (each arena is shifted along x so that several never overlap)::

    world/actor_<a>/scene/...                floor, walls, rocks, plants, stains (static)
    world/actor_<a>/targets                  white boxes, logged when they move
    world/actor_<a>/robots, .../headings     a box and a heading arrow per robot
    world/actor_<a>/movers                   the moving obstacles
    world/actor_<a>/trajectory/robot_<i>     points of the current episode, one colour per robot
    world/actor_<a>/last_episode/robot_<i>   every point of the episode that just ended (Fig. 9)
    images/actor_<a>                         top crops (upper row) and first-person views

An actor that steps several simulators (``actor.envs``) has an arena and an image per simulator:
``world/actor_<a>`` and ``images/actor_<a>`` are its first, ``world/actor_<a>_sim_<k>`` and
``images/actor_<a>_sim_<k>`` its simulator ``k`` >= 1 (the same subtrees).
    plots/episodes/{score,successes_last_100,length,collisions}
    plots/learner/{loss,mean_q,updates_per_s}
    plots/learner/{lag_versions_mean,lag_versions_p95,lag_s_mean,lag_s_p95}   policy lag
    plots/replay/{size,insert_per_s,sample_per_s,insert_lag_versions_p95,insert_lag_s_p95}
    plots/actors/actor_<a>/{steps_per_s,weights_lag,throttled_s,outage_s}
    log                                      a line per finished episode

Timelines: ``time`` (wall clock, on everything), ``step`` (the actor's env steps, on world and
images), ``episode`` (finished episodes of the run, on the episode plots). Poses are drawn at
most ``pose_hz`` times a second per arena; trajectories still keep every step.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common.config import WorldConfig
from common.wire import (
    ActorStatus,
    EpisodeEnd,
    Frames,
    LearnerStatus,
    Poses,
    ReplayStatus,
    Status,
)
from services.actor.scene import ROBOT_HEIGHT_M, TARGET_RGBA
from services.viewer.arena import arena, heading_arrows, rgba8

log = logging.getLogger("tfd.viewer")
# One colour per robot, as in the paper's Fig. 9 (Tableau 10).
ROBOT_COLOURS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
MOVER_COLOUR = (217, 115, 26)
ARENA_GAP_M = 2.0
POINT_Z_M = 0.03
SUCCESS_WINDOW = 100
MAX_ACTORS = 64  # arenas drawn side by side; more are not drawn (counted as rejected)


class RefusedError(ValueError):
    """A valid message the recorder will not draw: it is beyond the recorder's bounds (e.g. one
    arena more than :data:`MAX_ACTORS`). The viewer counts it as rejected on the message's key."""


def arena_name(actor: int, sim: int = 0) -> str:
    """The entity name of a simulator's arena (and image): ``actor_<a>``, ``actor_<a>_sim_<k>``."""
    return f"actor_{actor}" if sim == 0 else f"actor_{actor}_sim_{sim}"


def robot_colour(i: int) -> tuple[int, int, int]:
    return ROBOT_COLOURS[i % len(ROBOT_COLOURS)]


def mosaic(top: np.ndarray, fpv: np.ndarray) -> np.ndarray:
    """[N, H, W] top crops and first-person views -> one [2H + 2, N(W + 2) - 2] image."""
    n, h, w = top.shape
    out = np.full((2 * h + 2, n * (w + 2) - 2), 128, np.uint8)
    for i in range(n):
        out[:h, i * (w + 2) : i * (w + 2) + w] = top[i]
        out[h + 2 :, i * (w + 2) : i * (w + 2) + w] = fpv[i]
    return out


@dataclass
class _Track:
    """What the recorder keeps of one arena: its episode and the points drawn so far."""

    offset_x: float
    episode: int = -1
    step: int = 0
    points: list[list[tuple[float, float, float]]] = field(default_factory=list)
    targets: np.ndarray | None = None
    drawn_at: float = -np.inf
    closed: bool = False  # the episode's whole trajectory is logged
    expected: int = -1  # its number of poses, once its EpisodeEnd said how many steps it had
    traced: int = 0  # poses in the trajectory as last logged


class RerunDrawer:
    """Logs telemetry to ``rec``; see the module docstring for what goes where."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        world: WorldConfig,
        pose_hz: float = 10.0,
        actors: int = 1,
        clock: Callable[[], float] = time.time,
        trajectory_every: int = 10,
        max_actors: int = MAX_ACTORS,
    ) -> None:
        self.rec, self.world, self.clock = rec, world, clock
        self.shown = list(range(actors))  # actor ids the layout has views for
        rec.send_blueprint(blueprint(self.shown))
        self.pose_period_s = 1.0 / pose_hz
        self.trajectory_every = trajectory_every  # poses between re-logs of a trajectory
        self.max_actors = max_actors
        self.tracks: dict[tuple[int, int], _Track] = {}  # by (actor, simulator)
        self.episodes = 0
        self.recent: collections.deque[bool] = collections.deque(maxlen=SUCCESS_WINDOW)
        self.learner_version: int | None = None
        self._arena = arena(world)

    def _now(self, step: int | None = None) -> None:
        self.rec.reset_time()  # no timeline of the previous message carries over
        self.rec.set_time("time", timestamp=self.clock())
        if step is not None:
            self.rec.set_time("step", sequence=step)

    def _track(self, actor: int, sim: int) -> _Track:
        track = self.tracks.get((actor, sim))
        if track is None:
            if len(self.tracks) >= self.max_actors:
                raise RefusedError(
                    f"actor {actor} simulator {sim}: already drawing {self.max_actors} arenas"
                )
            w = self.world
            offset = len(self.tracks) * (w.arena_side_m + 2 * w.wall_thickness_m + ARENA_GAP_M)
            track = self.tracks[actor, sim] = _Track(offset)
            if actor not in self.shown:  # e.g. actors added on another machine
                self.shown = sorted({*self.shown, actor})
                self.rec.send_blueprint(blueprint(self.shown))
            base = f"world/{arena_name(actor, sim)}"
            self.rec.log(base, rr.Transform3D(translation=(offset, 0.0, 0.0)), static=True)
            for path, archetype in self._arena.items():
                self.rec.log(f"{base}/scene/{path}", archetype, static=True)
        return track

    @classmethod
    def to_file(cls, path: Path, world: WorldConfig, recording_id: str) -> RerunDrawer:
        """A recorder writing to ``path`` alone, drawing every pose (``tfd eval --record``)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        rec = rr.RecordingStream("tfdueling", recording_id=recording_id)
        rec.set_sinks(rr.FileSink(str(path)))
        return cls(rec, world, pose_hz=1e9, trajectory_every=25)

    def close(self, timeout_s: float = 10.0) -> None:
        """Flush what is logged and end the recording (a file is complete after this)."""
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:  # e.g. the data server is gone: nothing more to deliver
            log.warning("could not flush the recording: %s", exc)
        self.rec.disconnect()

    # ----------------------------------------------------------------- telemetry
    def draw(self, msg: Poses | Frames | EpisodeEnd | Status) -> None:
        """Draw any telemetry message or status reply, by its type."""
        if isinstance(msg, Poses):
            self.on_poses(msg)
        elif isinstance(msg, Frames):
            self.on_frames(msg)
        elif isinstance(msg, EpisodeEnd):
            self.on_episode(msg)
        else:
            self.on_status(msg)

    def on_poses(self, msg: Poses) -> None:
        track = self._track(msg.actor, msg.sim)
        base = f"world/{arena_name(msg.actor, msg.sim)}"
        self._now(msg.step)
        # A new episode number, a step count that went back or more poses after the end of the
        # episode (the actor restarted), or another number of robots: the trajectory starts anew.
        new_episode = (
            msg.episode != track.episode or msg.step < track.step or track.closed
            or len(msg.poses) != len(track.points)
        )  # fmt: skip
        if new_episode:
            self._close_episode(base, track)
            for i in range(len(msg.poses), len(track.points)):  # robots this actor no longer has
                for kind in ("trajectory", "last_episode"):
                    self.rec.log(f"{base}/{kind}/robot_{i}", rr.Clear(recursive=False))
            track.episode, track.closed, track.expected = msg.episode, False, -1
            track.points, track.traced = [[] for _ in range(len(msg.poses))], 0
        track.step = msg.step
        for i, (x, y, _) in enumerate(msg.poses):
            track.points[i].append((float(x), float(y), POINT_Z_M))
        if len(track.points[0]) == track.expected:  # the last pose came after the EpisodeEnd
            self._close_episode(base, track)
        if track.targets is None or not np.array_equal(track.targets, msg.targets):
            track.targets = msg.targets.copy()
            self._log_targets(base, msg.targets)
        now = time.monotonic()
        if not new_episode and now - track.drawn_at < self.pose_period_s:
            return
        track.drawn_at = now
        self._log_robots(base, msg)
        if len(track.points[0]) - track.traced >= self.trajectory_every or new_episode:
            # re-logged whole, so not every step: that would cost O(n^2) over an episode
            track.traced = len(track.points[0])
            for i, points in enumerate(track.points):
                self.rec.log(
                    f"{base}/trajectory/robot_{i}",
                    rr.Points3D(points, colors=robot_colour(i), radii=0.04),
                )

    def _log_targets(self, base: str, targets: np.ndarray) -> None:
        side, height = self.world.target_side_m / 2, self.world.target_height_m / 2
        self.rec.log(
            f"{base}/targets",
            rr.Boxes3D(
                centers=[(float(x), float(y), height) for x, y in targets],
                half_sizes=[(side, side, height)] * len(targets),
                colors=[rgba8(TARGET_RGBA)] * len(targets),
                fill_mode="solid",
            ),
        )

    def _log_robots(self, base: str, msg: Poses) -> None:
        half = (self.world.robot_length_m / 2, self.world.robot_width_m / 2, ROBOT_HEIGHT_M / 2)
        colours = [robot_colour(i) for i in range(len(msg.poses))]
        self.rec.log(
            f"{base}/robots",
            rr.Boxes3D(
                centers=[(float(x), float(y), half[2]) for x, y, _ in msg.poses],
                half_sizes=[half] * len(msg.poses),
                rotation_axis_angles=[
                    rr.RotationAxisAngle(axis=(0.0, 0.0, 1.0), radians=float(h))
                    for h in msg.poses[:, 2]
                ],
                colors=colours,
                labels=[f"robot {i}" for i in range(len(msg.poses))],
                fill_mode="solid",
            ),
        )
        self.rec.log(f"{base}/headings", heading_arrows(msg.poses, 0.6, colours))
        if len(msg.movers):
            self.rec.log(
                f"{base}/movers",
                rr.Boxes3D(
                    centers=[(float(x), float(y), 0.2) for x, y, _ in msg.movers],
                    half_sizes=[(0.2, 0.2, 0.2)] * len(msg.movers),
                    colors=[MOVER_COLOUR] * len(msg.movers),
                    fill_mode="solid",
                ),
            )

    def _close_episode(self, base: str, track: _Track) -> None:
        """Log every point of the episode that ended, once: when its ``EpisodeEnd`` and all of
        its poses are in (they travel apart and may cross), or else when the next episode's
        first poses arrive."""
        if track.episode < 0 or not track.points or track.closed:
            return
        track.closed = True
        for i, points in enumerate(track.points):
            self.rec.log(
                f"{base}/last_episode/robot_{i}",
                rr.Points3D(points, colors=robot_colour(i), radii=0.03),
            )

    def on_frames(self, msg: Frames) -> None:
        self._now(msg.step)
        image = rr.Image(mosaic(msg.top, msg.fpv), color_model="L").compress(jpeg_quality=90)
        self.rec.log(f"images/{arena_name(msg.actor, msg.sim)}", image)

    def on_episode(self, msg: EpisodeEnd) -> None:
        track = self.tracks.get((msg.actor, msg.sim))
        if track is not None and track.episode == msg.episode:
            track.expected = msg.steps + 1
            if track.points and len(track.points[0]) >= track.expected:
                self._now(track.step)
                self._close_episode(f"world/{arena_name(msg.actor, msg.sim)}", track)
        self.episodes += 1
        self.recent.append(msg.success)
        self._now()
        self.rec.set_time("episode", sequence=self.episodes)
        values = {
            "score": msg.score, "successes_last_100": float(sum(self.recent)),
            "length": float(msg.steps), "collisions": float(msg.collisions),
        }  # fmt: skip
        for name, value in values.items():
            self.rec.log(f"plots/episodes/{name}", rr.Scalars(value))
        outcome = "success" if msg.success else "no success"
        self.rec.log(
            "log",
            rr.TextLog(
                f"actor {msg.actor}{f' simulator {msg.sim}' if msg.sim else ''} episode "
                f"{msg.episode}: {outcome}, score {msg.score:.2f}, "
                f"{msg.steps} steps, {msg.collisions} collisions",
                level="INFO" if msg.success else "DEBUG",
            ),
        )

    def on_status(self, msg: Status) -> None:
        """Figures of the replay, the learner or an actor (their status replies); a figure that
        is not finite is not drawn."""
        self._now()
        names: dict[str, float] = {}
        if isinstance(msg, ReplayStatus):
            base = "plots/replay"
            names = {"size": msg.size, "insert_per_s": msg.insert_per_s}
            names["sample_per_s"] = msg.sample_per_s
            names["insert_lag_versions_p95"] = msg.insert_lag_versions_p95
            names["insert_lag_s_p95"] = msg.insert_lag_s_p95
        elif isinstance(msg, LearnerStatus):
            base = "plots/learner"
            names = {"loss": msg.loss, "mean_q": msg.mean_q, "updates_per_s": msg.updates_per_s}
            names |= {
                "lag_versions_mean": msg.lag_versions_mean, "lag_s_mean": msg.lag_s_mean,
                "lag_versions_p95": msg.lag_versions_p95, "lag_s_p95": msg.lag_s_p95,
            }  # fmt: skip
            self.learner_version = msg.weights_version
        elif isinstance(msg, ActorStatus):
            base = f"plots/actors/actor_{msg.actor}"
            names["steps_per_s"] = msg.steps_per_s
            names |= {"throttled_s": msg.throttled_s, "outage_s": msg.outage_s}
            if self.learner_version is not None:
                # the learner's version may be from the previous poll: never below zero
                names["weights_lag"] = float(max(self.learner_version - msg.weights_version, 0))
        for name, value in names.items():
            if math.isfinite(value):
                self.rec.log(f"{base}/{name}", rr.Scalars(float(value)))


def _series(name: str, *paths: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin="/plots", contents=list(paths), name=name)


def blueprint(actors: list[int], image_actors: int = 4) -> rrb.Blueprint:
    """The layout a person sees first: the arenas, the plots and the images of the first
    ``image_actors`` of ``actors`` (ids)."""
    e, ln, rp = "/plots/episodes", "/plots/learner", "/plots/replay"
    ids = actors
    plots = [
        _series("episode score", f"{e}/score"),
        _series("successes in the last 100 episodes", f"{e}/successes_last_100"),
        _series("episode length, collisions", f"{e}/length", f"{e}/collisions"),
        _series("learner loss, mean Q", f"{ln}/loss", f"{ln}/mean_q"),
        _series("learner updates/s", f"{ln}/updates_per_s"),
        _series(
            "policy lag (versions): mean, p95", f"{ln}/lag_versions_mean", f"{ln}/lag_versions_p95"
        ),
        _series("policy lag (s): mean, p95", f"{ln}/lag_s_mean", f"{ln}/lag_s_p95"),
        _series("replay size", f"{rp}/size"),
        _series("replay insert, sample rates", f"{rp}/insert_per_s", f"{rp}/sample_per_s"),
        _series(
            "arriving experience lag p95 (versions, s)",
            f"{rp}/insert_lag_versions_p95",
            f"{rp}/insert_lag_s_p95",
        ),
        _series("actor steps/s", *(f"/plots/actors/actor_{a}/steps_per_s" for a in ids)),
        _series(
            "actor weights lag (versions)", *(f"/plots/actors/actor_{a}/weights_lag" for a in ids)
        ),
        _series(
            "actor waits: on the rate limiter, on outages (s)",
            *(f"/plots/actors/actor_{a}/{w}" for a in ids for w in ("throttled_s", "outage_s")),
        ),
    ]
    images = [
        rrb.Spatial2DView(origin=f"/images/actor_{a}", name=f"actor {a}: top / first-person")
        for a in actors[:image_actors]
    ]
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="/world", name="arena"),
        rrb.Horizontal(*images, rrb.TextLogView(origin="/log", name="episodes")),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Grid(*plots, grid_columns=2), column_shares=[3, 2]),
        rrb.TimePanel(timeline="time"),
        collapse_panels=True,
    )
