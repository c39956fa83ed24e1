"""Kinematic moves with collision detection (docs/paper.md §1): the state of robots and obstacles.

A step moves the moving obstacles first, then the robots in index order (deterministic). A move
that would make a body overlap a wall, an obstacle or a robot is not applied: the body stays. For
a robot that counts as a collision of kind ``OBSTACLE`` or ``ROBOT`` (``ROBOT`` wins). A robot that
is run into by another robot has a ``ROBOT`` collision too, and one hit by a moving obstacle an
``OBSTACLE`` collision. A blocked moving obstacle bounces: its direction is mirrored about the
contact normal. Overlap is PyBullet's exact closest-point query between collision shapes.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pybullet as p

from common.config import ConfigError, WorldConfig
from services.actor.reward import OBSTACLE, ROBOT
from services.actor.scene import (
    MOVER_HALF_M,
    PLACEMENT_TRIES,
    ROBOT_HEIGHT_M,
    Layout,
    Scene,
    build_scene,
    draw_targets,
    yaw_quaternion,
)

FORWARD, LEFT, RIGHT = 0, 1, 2
ACTION_NAMES = ("forward", "left", "right")
ROBOT_Z_M = ROBOT_HEIGHT_M / 2 + 0.02
# Moving obstacles keep this far from robots at reset, so no episode starts with a hit.
MOVER_START_GAP_M = 1.0
F64 = npt.NDArray[np.float64]


def wrap_angle(a: float) -> float:
    """``a`` in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


class World:
    """Robots, moving obstacles and targets in one PyBullet client; no rendering, no rewards."""

    def __init__(self, client: int, cfg: WorldConfig, layout: Layout) -> None:
        self.client = client
        self.cfg = cfg
        self.layout = layout
        self.scene: Scene = build_scene(client, cfg, layout)
        self.robot_poses: F64 = np.zeros((cfg.num_robots, 3))  # x, y, heading (rad)
        self.mover_poses: F64 = np.zeros((cfg.num_moving_obstacles, 3))  # x, y, direction (rad)
        self.obstacle_xy: F64 = np.array(
            [o.xy for o in layout.obstacles], dtype=np.float64
        ).reshape(-1, 2)
        self.targets: F64 = layout.targets.copy()
        self._robot_reach = math.hypot(cfg.robot_length_m, cfg.robot_width_m) / 2
        self._mover_reach = MOVER_HALF_M * math.sqrt(2)

    # ----------------------------------------------------------------- placement
    def _set_robot(self, i: int, x: float, y: float, heading: float) -> None:
        p.resetBasePositionAndOrientation(
            self.scene.robots[i],
            (x, y, ROBOT_Z_M),
            yaw_quaternion(heading),
            physicsClientId=self.client,
        )

    def _set_mover(self, k: int, x: float, y: float) -> None:
        p.resetBasePositionAndOrientation(
            self.scene.movers[k], (x, y, MOVER_HALF_M), (0, 0, 0, 1), physicsClientId=self.client
        )

    def place_robot(self, i: int, x: float, y: float, heading: float) -> None:
        self._set_robot(i, x, y, heading)
        self.robot_poses[i] = (x, y, wrap_angle(heading))

    def place_moving_obstacle(self, k: int, x: float, y: float, direction: float) -> None:
        self._set_mover(k, x, y)
        self.mover_poses[k] = (x, y, wrap_angle(direction))

    def place_target(self, k: int, x: float, y: float) -> None:
        body = self.scene.targets[k]
        z = self.cfg.target_height_m / 2
        p.resetBasePositionAndOrientation(
            body, (x, y, z), (0, 0, 0, 1), physicsClientId=self.client
        )
        self.targets[k] = (x, y)

    def place_obstacle(self, k: int, x: float, y: float) -> None:
        """Move static obstacle ``k`` (rock heap or plant) so that its centre is at (x, y)."""
        for body, part in zip(self.scene.obstacles[k], self.layout.obstacles[k].parts, strict=True):
            pos = (x + part.offset[0], y + part.offset[1], part.offset[2])
            p.resetBasePositionAndOrientation(
                body, pos, yaw_quaternion(part.yaw), physicsClientId=self.client
            )
        self.obstacle_xy[k] = (x, y)

    # ----------------------------------------------------------------- overlap queries
    def _contacts(self, body: int, other: int) -> list[tuple[float, float]]:
        """Contact normals (xy, pointing from ``other`` to ``body``) where the two overlap."""
        points = p.getClosestPoints(body, other, 0.0, physicsClientId=self.client)
        return [(pt[7][0], pt[7][1]) for pt in points if pt[8] < 0.0]

    def _static_near(self, x: float, y: float, reach: float) -> list[int]:
        # walls are built +x, -x, +y, -y; a wall can only be touched within ``reach`` of its face
        half = self.cfg.arena_side_m / 2 - reach - 0.05
        near_wall = (x > half, x < -half, y > half, y < -half)
        bodies = [wall for wall, near in zip(self.scene.walls, near_wall, strict=True) if near]
        for k, parts in enumerate(self.scene.obstacles):
            ox, oy = self.obstacle_xy[k]
            if math.hypot(x - ox, y - oy) < reach + self.layout.obstacles[k].radius + 0.05:
                bodies.extend(parts)
        return bodies

    def _movers_near(self, x: float, y: float, reach: float, skip: int = -1) -> list[int]:
        limit = reach + self._mover_reach + 0.05
        return [
            self.scene.movers[k]
            for k, (mx, my, _) in enumerate(self.mover_poses)
            if k != skip and math.hypot(x - mx, y - my) < limit
        ]

    def _robots_near(self, x: float, y: float, reach: float, skip: int = -1) -> list[int]:
        limit = reach + self._robot_reach + 0.05
        return [
            j
            for j, (rx, ry, _) in enumerate(self.robot_poses)
            if j != skip and math.hypot(x - rx, y - ry) < limit
        ]

    def robot_blockers(self, i: int, x: float, y: float) -> tuple[bool, list[int]]:
        """With robot ``i`` already set at (x, y): does it overlap an obstacle, and which robots?"""
        body = self.scene.robots[i]
        reach = self._robot_reach
        solids = self._static_near(x, y, reach) + self._movers_near(x, y, reach)
        hit_obstacle = any(self._contacts(body, other) for other in solids)
        robots = [
            j
            for j in self._robots_near(x, y, reach, skip=i)
            if self._contacts(body, self.scene.robots[j])
        ]
        return hit_obstacle, robots

    # ----------------------------------------------------------------- the step
    def step(self, actions: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """Apply one action per robot; returns the collision kind of each robot this step."""
        collision = np.zeros(self.cfg.num_robots, dtype=np.int64)
        for k in range(len(self.mover_poses)):
            self._step_mover(k, collision)
        turn = math.radians(self.cfg.turn_step_deg)
        for i, action in enumerate(actions):
            x, y, th = self.robot_poses[i]
            if action == FORWARD:
                x, y = (
                    x + self.cfg.forward_step_m * math.cos(th),
                    y + self.cfg.forward_step_m * math.sin(th),
                )
            else:
                th = wrap_angle(th + (turn if action == LEFT else -turn))
            self._set_robot(i, x, y, th)
            hit_obstacle, robots = self.robot_blockers(i, x, y)
            if hit_obstacle or robots:
                self._set_robot(i, *self.robot_poses[i])
                collision[i] = ROBOT if robots else max(collision[i], OBSTACLE)
                collision[robots] = ROBOT
            else:
                self.robot_poses[i] = (x, y, th)
        return collision

    def _step_mover(self, k: int, collision: npt.NDArray[np.int64]) -> None:
        x, y, direction = self.mover_poses[k]
        step = self.cfg.moving_obstacle_step_m
        nx, ny = x + step * math.cos(direction), y + step * math.sin(direction)
        body = self.scene.movers[k]
        self._set_mover(k, nx, ny)
        reach = self._mover_reach
        normals: list[tuple[float, float]] = []
        for other in self._static_near(nx, ny, reach) + self._movers_near(nx, ny, reach, skip=k):
            normals.extend(self._contacts(body, other))
        for j in self._robots_near(nx, ny, reach):
            found = self._contacts(body, self.scene.robots[j])
            if found:
                normals.extend(found)
                collision[j] = max(collision[j], OBSTACLE)
        if not normals:
            self.mover_poses[k, :2] = (nx, ny)
            return
        self._set_mover(k, x, y)
        self.mover_poses[k, 2] = _bounce(direction, normals[0])

    # ----------------------------------------------------------------- reset
    def reset(self, rng: np.random.Generator) -> None:
        """New targets if configured, then random free poses for movers and robots."""
        if self.cfg.redraw_targets_each_episode:
            for k, (x, y) in enumerate(draw_targets(rng, self.cfg, self.layout.obstacles)):
                self.place_target(k, float(x), float(y))
        far = -10.0 * self.cfg.arena_side_m  # park everything outside while drawing
        for i in range(self.cfg.num_robots):
            self.place_robot(i, far - 3 * i, far, 0.0)
        for k in range(len(self.mover_poses)):
            self.place_moving_obstacle(k, -far + 3 * k, -far, 0.0)
        for k in range(len(self.mover_poses)):
            self._draw_mover(k, rng)
        for i in range(self.cfg.num_robots):
            self._draw_robot(i, rng)

    def _random_xy(self, rng: np.random.Generator, reach: float) -> tuple[float, float]:
        lim = self.cfg.arena_side_m / 2 - reach
        x, y = rng.uniform(-lim, lim, size=2)
        return float(x), float(y)

    def _draw_mover(self, k: int, rng: np.random.Generator) -> None:
        for _ in range(PLACEMENT_TRIES):
            x, y = self._random_xy(rng, self._mover_reach)
            direction = float(rng.uniform(-math.pi, math.pi))
            self.place_moving_obstacle(k, x, y, direction)
            body = self.scene.movers[k]
            others = self._static_near(x, y, self._mover_reach) + self._movers_near(
                x, y, self._mover_reach, k
            )
            if not any(self._contacts(body, o) for o in others):
                return
        raise ConfigError(
            "cannot place the moving obstacles: arena too crowded", "world.num_moving_obstacles"
        )

    def _draw_robot(self, i: int, rng: np.random.Generator) -> None:
        contact = self.cfg.target_radius_m + self.cfg.robot_radius_m
        for _ in range(PLACEMENT_TRIES):
            x, y = self._random_xy(rng, self._robot_reach)
            heading = float(rng.uniform(-math.pi, math.pi))
            if np.min(np.hypot(self.targets[:, 0] - x, self.targets[:, 1] - y)) <= contact:
                continue
            if (
                len(self.mover_poses)
                and np.min(np.hypot(self.mover_poses[:, 0] - x, self.mover_poses[:, 1] - y))
                < MOVER_START_GAP_M
            ):
                continue
            self.place_robot(i, x, y, heading)
            hit_obstacle, robots = self.robot_blockers(i, x, y)
            if not hit_obstacle and not robots:
                return
        raise ConfigError("cannot place the robots: arena too crowded", "world.num_robots")

    # ----------------------------------------------------------------- targets
    def target_distances(self) -> tuple[F64, npt.NDArray[np.int64]]:
        """Per robot: centre distance to the nearest target and that target's index."""
        diff = self.robot_poses[:, None, :2] - self.targets[None, :, :]  # [N, T, 2]
        dist = np.hypot(diff[..., 0], diff[..., 1])  # [N, T]
        nearest = np.argmin(dist, axis=1)
        return dist[np.arange(len(dist)), nearest], nearest


def _bounce(direction: float, normal: tuple[float, float]) -> float:
    """Mirror a heading about a contact normal; reverse it if the normal is degenerate."""
    nx, ny = normal
    norm = math.hypot(nx, ny)
    dx, dy = math.cos(direction), math.sin(direction)
    if norm < 1e-9:
        return wrap_angle(direction + math.pi)
    nx, ny = nx / norm, ny / norm
    dot = dx * nx + dy * ny
    if dot >= 0:  # already moving away: turn round so the next step is not the same overlap
        return wrap_angle(direction + math.pi)
    return math.atan2(dy - 2 * dot * ny, dx - 2 * dot * nx)
