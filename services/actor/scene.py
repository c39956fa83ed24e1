"""Building the arena of docs/paper.md §1 in a PyBullet client.

The layout (where each rock heap, plant, stain and target goes, and what shape it has) is drawn
from ``scene_seed`` by :func:`draw_layout`, which is pure numpy; :func:`build_scene` turns it into
bodies. Everything is static (mass 0) and moved kinematically by :mod:`services.actor.world`.

Colours are chosen for the grayscale frames: sand floor (~180), rock walls and heaps (~105-130),
green plants (~100), orange moving obstacles (~135), dark stains (~45), black robots (~15) with a
white front stripe, white targets (~250). The grey crop fill is 128.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from common.config import ConfigError, WorldConfig

Rgba = tuple[float, float, float, float]
FLOOR_RGBA: Rgba = (0.78, 0.70, 0.52, 1.0)
WALL_RGBA: Rgba = (0.45, 0.42, 0.38, 1.0)
ROCK_RGBAS: tuple[Rgba, ...] = (
    (0.52, 0.50, 0.48, 1.0),
    (0.55, 0.45, 0.35, 1.0),
    (0.40, 0.38, 0.36, 1.0),
)
TRUNK_RGBA: Rgba = (0.40, 0.26, 0.13, 1.0)
CROWN_RGBA: Rgba = (0.20, 0.52, 0.18, 1.0)
MOVER_RGBA: Rgba = (0.85, 0.45, 0.10, 1.0)
TARGET_RGBA: Rgba = (1.0, 1.0, 1.0, 1.0)
ROBOT_RGBA: Rgba = (0.05, 0.05, 0.05, 1.0)
ROBOT_FRONT_RGBA: Rgba = (0.95, 0.95, 0.95, 1.0)
ROBOT_HEIGHT_M = 0.2
MOVER_HALF_M = 0.2
PLACEMENT_TRIES = 2000


@dataclass(frozen=True)
class Part:
    """One primitive of a static obstacle, relative to the obstacle's centre."""

    shape: int  # p.GEOM_BOX, p.GEOM_SPHERE or p.GEOM_CYLINDER
    size: tuple[float, ...]  # box half extents, (radius,) or (radius, length)
    offset: tuple[float, float, float]
    yaw: float
    rgba: Rgba


@dataclass(frozen=True)
class ObstacleLayout:
    """A rock heap or a plant: its parts and the radius of a circle that holds them."""

    kind: str
    xy: tuple[float, float]
    radius: float
    parts: tuple[Part, ...]


@dataclass(frozen=True)
class Layout:
    """Everything ``scene_seed`` decides."""

    obstacles: tuple[ObstacleLayout, ...]
    stains: tuple[ObstacleLayout, ...]
    targets: np.ndarray  # [N, 2] float, metres


def _rock_heap(rng: np.random.Generator) -> tuple[float, tuple[Part, ...]]:
    """A heap of two to four rocks of one of several shapes; returns (radius, parts)."""
    rgba = ROCK_RGBAS[int(rng.integers(len(ROCK_RGBAS)))]
    style = int(rng.integers(3))
    parts: list[Part] = []
    count = int(rng.integers(2, 5))
    for _ in range(count):
        off = (float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3)))
        yaw = float(rng.uniform(0, math.pi))
        if style == 0:  # boulders
            r = float(rng.uniform(0.18, 0.32))
            parts.append(Part(p.GEOM_SPHERE, (r,), (off[0], off[1], r * 0.6), 0.0, rgba))
        elif style == 1:  # slabs
            half = (
                float(rng.uniform(0.15, 0.3)),
                float(rng.uniform(0.1, 0.2)),
                float(rng.uniform(0.1, 0.3)),
            )
            parts.append(Part(p.GEOM_BOX, half, (off[0], off[1], half[2]), yaw, rgba))
        else:  # columns
            r, h = float(rng.uniform(0.12, 0.22)), float(rng.uniform(0.3, 0.7))
            parts.append(Part(p.GEOM_CYLINDER, (r, h), (off[0], off[1], h / 2), 0.0, rgba))
    radius = max(math.hypot(pt.offset[0], pt.offset[1]) + _part_reach(pt) for pt in parts)
    return radius, tuple(parts)


def _part_reach(part: Part) -> float:
    if part.shape == p.GEOM_BOX:
        return math.hypot(part.size[0], part.size[1])
    return part.size[0]


def _plant(rng: np.random.Generator) -> tuple[float, tuple[Part, ...]]:
    """A trunk with one or two green crowns low enough to be hit; returns (radius, parts)."""
    trunk_h = float(rng.uniform(0.4, 0.7))
    crown_r = float(rng.uniform(0.25, 0.4))
    parts = [Part(p.GEOM_CYLINDER, (0.07, trunk_h), (0.0, 0.0, trunk_h / 2), 0.0, TRUNK_RGBA)]
    parts.append(Part(p.GEOM_SPHERE, (crown_r,), (0.0, 0.0, trunk_h), 0.0, CROWN_RGBA))
    if rng.random() < 0.5:  # a second, smaller crown to one side
        small = crown_r * 0.7
        dx = crown_r * 0.8
        parts.append(Part(p.GEOM_SPHERE, (small,), (dx, 0.0, trunk_h * 0.7), 0.0, CROWN_RGBA))
        return dx + small, tuple(parts)
    return crown_r, tuple(parts)


def _stain(rng: np.random.Generator) -> tuple[float, tuple[Part, ...]]:
    """One to three overlapping flat dark patches: an irregular blot on the floor."""
    shade = float(rng.uniform(0.12, 0.25))
    rgba: Rgba = (shade, shade * 0.95, shade * 0.9, 1.0)
    parts: list[Part] = []
    for _ in range(int(rng.integers(1, 4))):
        off = (float(rng.uniform(-0.25, 0.25)), float(rng.uniform(-0.25, 0.25)), 0.001)
        if rng.random() < 0.5:
            parts.append(
                Part(p.GEOM_CYLINDER, (float(rng.uniform(0.12, 0.35)), 0.002), off, 0.0, rgba)
            )
        else:
            half = (float(rng.uniform(0.1, 0.35)), float(rng.uniform(0.06, 0.2)), 0.001)
            parts.append(Part(p.GEOM_BOX, half, off, float(rng.uniform(0, math.pi)), rgba))
    radius = max(math.hypot(pt.offset[0], pt.offset[1]) + _part_reach(pt) for pt in parts)
    return radius, tuple(parts)


def _free_point(
    rng: np.random.Generator,
    half_side: float,
    radius: float,
    taken: list[tuple[float, float, float]],
    clearance: float,
    what: str,
) -> tuple[float, float]:
    """A centre whose circle keeps ``clearance`` from the walls and from every taken circle."""
    lim = half_side - radius - clearance
    if lim > 0:
        for _ in range(PLACEMENT_TRIES):
            x, y = (float(v) for v in rng.uniform(-lim, lim, size=2))
            if all(math.hypot(x - tx, y - ty) >= radius + tr + clearance for tx, ty, tr in taken):
                return x, y
    raise ConfigError(
        f"cannot place {what} in a {2 * half_side:g} m arena: too crowded "
        "(lower world.num_rock_heaps / num_plants / obstacle_clearance_m or raise arena_side_m)",
        "world.arena_side_m",
    )


def draw_targets(
    rng: np.random.Generator, cfg: WorldConfig, obstacles: tuple[ObstacleLayout, ...]
) -> np.ndarray:
    """Target centres [N, 2] clear of each other and of the obstacles."""
    half = cfg.arena_side_m / 2
    reach = cfg.target_radius_m * math.sqrt(2)
    taken = [(o.xy[0], o.xy[1], o.radius) for o in obstacles]
    targets = []
    for k in range(cfg.num_robots):
        xy = _free_point(rng, half, reach, taken, cfg.obstacle_clearance_m, f"target {k}")
        taken.append((xy[0], xy[1], reach))
        targets.append(xy)
    return np.asarray(targets, dtype=np.float64)


def draw_layout(cfg: WorldConfig) -> Layout:
    """Obstacles, stains and targets of the scene, all from ``cfg.scene_seed``."""
    rng = np.random.default_rng(cfg.scene_seed)
    half = cfg.arena_side_m / 2
    taken: list[tuple[float, float, float]] = []
    obstacles: list[ObstacleLayout] = []
    kinds = ["rock"] * cfg.num_rock_heaps + ["plant"] * cfg.num_plants
    for k, kind in enumerate(kinds):
        radius, parts = _rock_heap(rng) if kind == "rock" else _plant(rng)
        xy = _free_point(rng, half, radius, taken, cfg.obstacle_clearance_m, f"{kind} {k}")
        taken.append((xy[0], xy[1], radius))
        obstacles.append(ObstacleLayout(kind, xy, radius, parts))
    targets = draw_targets(rng, cfg, tuple(obstacles))
    stains = []
    for _ in range(cfg.num_stains):
        radius, parts = _stain(rng)
        lim = half - radius
        xy = (float(rng.uniform(-lim, lim)), float(rng.uniform(-lim, lim)))
        stains.append(ObstacleLayout("stain", xy, radius, parts))
    return Layout(tuple(obstacles), tuple(stains), targets)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation by ``yaw`` radians about the vertical."""
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


@dataclass
class Scene:
    """Body ids of one built scene. Static obstacles are lists of part bodies."""

    client: int
    walls: list[int] = field(default_factory=list)
    obstacles: list[list[int]] = field(default_factory=list)
    movers: list[int] = field(default_factory=list)
    targets: list[int] = field(default_factory=list)
    robots: list[int] = field(default_factory=list)


def _body(client: int, part: Part, xy: tuple[float, float], collide: bool) -> int:
    kw = {"physicsClientId": client}
    if part.shape == p.GEOM_BOX:
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=part.size, rgbaColor=part.rgba, **kw)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=part.size, **kw) if collide else -1
    elif part.shape == p.GEOM_SPHERE:
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=part.size[0], rgbaColor=part.rgba, **kw)
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=part.size[0], **kw) if collide else -1
    else:
        r, h = part.size
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=r, length=h, rgbaColor=part.rgba, **kw)
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=h, **kw) if collide else -1
    pos = (xy[0] + part.offset[0], xy[1] + part.offset[1], part.offset[2])
    return int(p.createMultiBody(0, col, vis, pos, yaw_quaternion(part.yaw), **kw))


def _robot(client: int, cfg: WorldConfig) -> int:
    """A black box with a white stripe across the top of its front (the +x end)."""
    kw = {"physicsClientId": client}
    half = (cfg.robot_length_m / 2, cfg.robot_width_m / 2, ROBOT_HEIGHT_M / 2)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, **kw)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=ROBOT_RGBA, **kw)
    stripe_half = (cfg.robot_length_m * 0.12, half[1] * 0.95, 0.01)
    stripe = p.createVisualShape(
        p.GEOM_BOX, halfExtents=stripe_half, rgbaColor=ROBOT_FRONT_RGBA, **kw
    )
    body = p.createMultiBody(
        0, col, vis, (0.0, 0.0, half[2] + 0.02),
        linkMasses=[0], linkCollisionShapeIndices=[-1], linkVisualShapeIndices=[stripe],
        linkPositions=[(half[0] - stripe_half[0], 0.0, half[2] + 0.005)],
        linkOrientations=[(0, 0, 0, 1)], linkInertialFramePositions=[(0, 0, 0)],
        linkInertialFrameOrientations=[(0, 0, 0, 1)], linkParentIndices=[0],
        linkJointTypes=[p.JOINT_FIXED], linkJointAxis=[(0, 0, 1)], **kw,
    )  # fmt: skip
    return int(body)


def build_scene(client: int, cfg: WorldConfig, layout: Layout) -> Scene:
    """Create every body of ``layout`` plus walls, floor, moving obstacles and robots."""
    scene = Scene(client)
    half, t = cfg.arena_side_m / 2, cfg.wall_thickness_m
    floor = Part(p.GEOM_BOX, (half + t, half + t, 0.05), (0.0, 0.0, -0.05), 0.0, FLOOR_RGBA)
    _body(client, floor, (0.0, 0.0), collide=False)
    h = cfg.wall_height_m
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        size = (t / 2, half + t, h / 2) if sx else (half + t, t / 2, h / 2)
        xy = (sx * (half + t / 2), sy * (half + t / 2))
        scene.walls.append(
            _body(client, Part(p.GEOM_BOX, size, (0, 0, h / 2), 0.0, WALL_RGBA), xy, True)
        )
    for stain in layout.stains:
        for part in stain.parts:
            _body(client, part, stain.xy, collide=False)
    for obstacle in layout.obstacles:
        scene.obstacles.append([_body(client, part, obstacle.xy, True) for part in obstacle.parts])
    side = cfg.target_side_m / 2
    target = Part(
        p.GEOM_BOX,
        (side, side, cfg.target_height_m / 2),
        (0, 0, cfg.target_height_m / 2),
        0.0,
        TARGET_RGBA,
    )
    for xy in layout.targets:
        scene.targets.append(_body(client, target, (float(xy[0]), float(xy[1])), collide=False))
    mover = Part(p.GEOM_BOX, (MOVER_HALF_M,) * 3, (0, 0, MOVER_HALF_M), 0.0, MOVER_RGBA)
    for _ in range(cfg.num_moving_obstacles):
        scene.movers.append(_body(client, mover, (0.0, 0.0), collide=True))
    for _ in range(cfg.num_robots):
        scene.robots.append(_robot(client, cfg))
    return scene
