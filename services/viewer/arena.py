"""The static arena (docs/paper.md §1) as Rerun archetypes, from the simulator's own layout.

The layout depends only on the world config (``scene_seed``), so the viewer rebuilds it with
:func:`services.actor.scene.draw_layout` instead of receiving it over the wire: floor, rock walls,
rock heaps and plants (boxes, spheres and cylinders, as in PyBullet) and the ground stains.
Targets and moving obstacles move, so they come with the actors' pose telemetry.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import numpy as np
import pybullet as p
import rerun as rr

from common.config import WorldConfig
from services.actor.scene import FLOOR_RGBA, WALL_RGBA, ObstacleLayout, Part, Rgba, draw_layout

Archetype = rr.Boxes3D | rr.Ellipsoids3D | rr.Cylinders3D


def rgba8(rgba: Rgba) -> tuple[int, int, int, int]:
    r, g, b, a = (round(255 * c) for c in rgba)
    return r, g, b, a


def _yaw(yaw: float) -> rr.RotationAxisAngle:
    return rr.RotationAxisAngle(axis=(0.0, 0.0, 1.0), radians=yaw)


def _parts(items: Iterable[ObstacleLayout]) -> Iterator[tuple[Part, tuple[float, float, float]]]:
    for item in items:
        for part in item.parts:
            x, y, z = part.offset
            yield part, (item.xy[0] + x, item.xy[1] + y, z)


def _shapes(parts: list[tuple[Part, tuple[float, float, float]]]) -> dict[str, Archetype]:
    """One batched archetype per primitive kind (boxes, spheres, cylinders)."""
    out: dict[str, Archetype] = {}
    boxes = [(pt, c) for pt, c in parts if pt.shape == p.GEOM_BOX]
    balls = [(pt, c) for pt, c in parts if pt.shape == p.GEOM_SPHERE]
    cylinders = [(pt, c) for pt, c in parts if pt.shape == p.GEOM_CYLINDER]
    if boxes:
        out["boxes"] = rr.Boxes3D(
            centers=[c for _, c in boxes],
            half_sizes=[pt.size for pt, _ in boxes],
            rotation_axis_angles=[_yaw(pt.yaw) for pt, _ in boxes],
            colors=[rgba8(pt.rgba) for pt, _ in boxes],
            fill_mode="solid",
        )
    if balls:
        out["spheres"] = rr.Ellipsoids3D(
            centers=[c for _, c in balls],
            half_sizes=[(pt.size[0],) * 3 for pt, _ in balls],
            colors=[rgba8(pt.rgba) for pt, _ in balls],
            fill_mode="solid",
        )
    if cylinders:
        out["cylinders"] = rr.Cylinders3D(
            centers=[c for _, c in cylinders],
            radii=[pt.size[0] for pt, _ in cylinders],
            lengths=[pt.size[1] for pt, _ in cylinders],
            colors=[rgba8(pt.rgba) for pt, _ in cylinders],
            fill_mode="solid",
        )
    return out


def arena(world: WorldConfig) -> dict[str, Archetype]:
    """Entity path (relative to an actor's arena) -> archetype, for everything static."""
    layout = draw_layout(world)
    half, t, h = world.arena_side_m / 2, world.wall_thickness_m, world.wall_height_m
    out: dict[str, Archetype] = {
        "floor": rr.Boxes3D(
            centers=[(0.0, 0.0, -0.05)],
            half_sizes=[(half + t, half + t, 0.05)],
            colors=[rgba8(FLOOR_RGBA)],
            fill_mode="solid",
        )
    }
    walls = []
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        size = (t / 2, half + t, h / 2) if sx else (half + t, t / 2, h / 2)
        walls.append(((sx * (half + t / 2), sy * (half + t / 2), h / 2), size))
    out["walls"] = rr.Boxes3D(
        centers=[c for c, _ in walls],
        half_sizes=[s for _, s in walls],
        colors=[rgba8(WALL_RGBA)] * 4,
        fill_mode="solid",
    )
    for kind in ("rock", "plant"):
        items = [o for o in layout.obstacles if o.kind == kind]
        for shape, archetype in _shapes(list(_parts(items))).items():
            out[f"{kind}s/{shape}"] = archetype
    for shape, archetype in _shapes(list(_parts(layout.stains))).items():
        out[f"stains/{shape}"] = archetype
    return out


def heading_arrows(
    poses: np.ndarray, length_m: float, colours: list[tuple[int, int, int]]
) -> rr.Arrows3D:
    """Arrows from each robot's centre along its heading (a box alone hides which end is front)."""
    vectors = [(length_m * math.cos(h), length_m * math.sin(h), 0.0) for h in poses[:, 2]]
    origins = [(float(x), float(y), 0.25) for x, y in poses[:, :2]]
    return rr.Arrows3D(origins=origins, vectors=vectors, radii=0.03, colors=colours)
