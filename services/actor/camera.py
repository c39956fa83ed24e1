"""The two observations of docs/paper.md §3: robot-centred top-view crops and first-person frames.

Top view ``T``: rendered once per step from high above the arena centre with a very narrow field
of view (PyBullet's TinyRenderer does not draw orthographic projections; at 100 m a 0.5 m wall
shifts by under half a pixel). ``T`` covers the floor and the walls. For each robot a square of
side ``w = top_crop_scale * arena_side_m`` centred on it is cut out of ``T``, unrotated; whatever
falls outside ``T`` is grey (128). ``T`` is first area-resampled to the crop's scale, then each crop
is a sub-pixel translation of it, so the crops cost microseconds.

First-person view ``F``: one camera per robot at the middle of its front edge, ``fpv_height_m``
above the floor, looking level along the heading.

Image axes: row 0 of a top-view frame is the +y edge, column 0 the -x edge.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt
import pybullet as p

from common.config import WorldConfig

GREY_FILL = 128
TOP_CAMERA_HEIGHT_M = 100.0
LIGHT_DIRECTION = (0.4, 0.3, 1.0)
FPV_NEAR_M = 0.02
Image = npt.NDArray[np.uint8]


def render_rgba(client: int, px: int, view: list[float], proj: list[float]) -> Image:
    """One TinyRenderer image ``[px, px, 4]`` uint8. The only call that renders."""
    _, _, rgba, _, _ = p.getCameraImage(
        px,
        px,
        view,
        proj,
        lightDirection=LIGHT_DIRECTION,
        shadow=0,
        renderer=p.ER_TINY_RENDERER,
        flags=p.ER_NO_SEGMENTATION_MASK,
        physicsClientId=client,
    )
    return np.asarray(rgba, dtype=np.uint8).reshape(px, px, 4)


def to_gray(rgba: Image) -> Image:
    return np.asarray(cv2.cvtColor(rgba, cv2.COLOR_RGBA2GRAY), dtype=np.uint8)


class TopCamera:
    """The top view ``T`` and the per-robot crops ``s_T``."""

    def __init__(self, cfg: WorldConfig) -> None:
        self.cfg = cfg
        self.extent_m = cfg.arena_side_m + 2 * cfg.wall_thickness_m  # side of the square T shows
        half = self.extent_m / 2
        self.view = list(p.computeViewMatrix((0, 0, TOP_CAMERA_HEIGHT_M), (0, 0, 0), (0, 1, 0)))
        fov = 2 * math.degrees(math.atan(half / TOP_CAMERA_HEIGHT_M))
        self.proj = list(
            p.computeProjectionMatrixFOV(fov, 1.0, TOP_CAMERA_HEIGHT_M - 5, TOP_CAMERA_HEIGHT_M + 5)
        )
        crop_m = cfg.top_crop_scale * cfg.arena_side_m
        self.out_px_per_m = cfg.image_px / crop_m
        self.small_px = max(1, round(self.extent_m * self.out_px_per_m))

    def render(self, client: int, px: int | None = None) -> Image:
        """``T`` as RGBA at ``px`` (default ``top_render_px``)."""
        return render_rgba(client, px or self.cfg.top_render_px, self.view, self.proj)

    def shrink(self, top_gray: Image) -> Image:
        """``T`` resampled (area average) to the crops' pixels per metre."""
        return np.asarray(
            cv2.resize(top_gray, (self.small_px, self.small_px), interpolation=cv2.INTER_AREA),
            dtype=np.uint8,
        )

    def crop(self, small: Image, x: float, y: float) -> Image:
        """The ``image_px`` square of ``small`` centred on world point (x, y); grey outside."""
        out = self.cfg.image_px
        k = self.out_px_per_m * self.extent_m / self.small_px  # ~1: corrects rounding of small_px
        scale = self.small_px / self.extent_m  # small-image pixels per metre
        # pixel centre coordinates of (x, y) in the small image
        u = (x + self.extent_m / 2) * scale - 0.5
        v = (self.extent_m / 2 - y) * scale - 0.5
        c = (out - 1) / 2
        m = np.array([[k, 0.0, c - k * u], [0.0, k, c - k * v]], dtype=np.float64)
        return np.asarray(
            cv2.warpAffine(
                small,
                m,
                (out, out),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=GREY_FILL,
            ),
            dtype=np.uint8,
        )

    def world_to_pixel(self, x: float, y: float, px: int) -> tuple[float, float]:
        """Column and row of world point (x, y) in a ``px``-sided rendering of ``T``."""
        scale = px / self.extent_m
        return (x + self.extent_m / 2) * scale - 0.5, (self.extent_m / 2 - y) * scale - 0.5


class FirstPersonCamera:
    """The first-person frames ``s_F``."""

    def __init__(self, cfg: WorldConfig) -> None:
        self.cfg = cfg
        self.proj = list(
            p.computeProjectionMatrixFOV(cfg.fpv_fov_deg, 1.0, FPV_NEAR_M, cfg.fpv_far_m)
        )

    def view(self, x: float, y: float, heading: float) -> list[float]:
        dx, dy = math.cos(heading), math.sin(heading)
        front = self.cfg.robot_length_m / 2 + 0.005
        eye = (x + front * dx, y + front * dy, self.cfg.fpv_height_m)
        target = (eye[0] + dx, eye[1] + dy, self.cfg.fpv_height_m)
        return list(p.computeViewMatrix(eye, target, (0, 0, 1)))

    def render(
        self, client: int, x: float, y: float, heading: float, px: int | None = None
    ) -> Image:
        """``F`` as RGBA at ``px`` (default ``image_px``)."""
        return render_rgba(client, px or self.cfg.image_px, self.view(x, y, heading), self.proj)
