"""``tfd preview``: one PNG sheet of the world and of what each robot's network sees."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from common.config import WorldConfig
from services.actor.camera import Image
from services.actor.env import MultiRobotEnv

TOP_PX = 512
TILE_PX = 256
PAD = 12
LABEL_H = 28
BACKGROUND = 255
LEGEND = (
    "targets: white blocks | robots: black, white stripe at the front | stains: dark blots",
    "rocks and walls: grey/brown | plants: green | moving obstacles: orange | grey: outside view",
)


def _label(canvas: Image, text: str, x: int, y: int, scale: float = 0.5) -> None:
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)


def _tile(frame: Image) -> Image:
    """A 64x64 grayscale frame blown up without smoothing, as BGR."""
    big = cv2.resize(frame, (TILE_PX, TILE_PX), interpolation=cv2.INTER_NEAREST)
    return np.asarray(cv2.cvtColor(big, cv2.COLOR_GRAY2BGR), dtype=np.uint8)


def render_sheet(env: MultiRobotEnv) -> Image:
    """The sheet as a BGR image: the colour top view, then per robot its two network inputs."""
    obs = env.observe()
    n = len(env.possible_agents)
    top = env.top_camera.render(env.client, TOP_PX)
    top_bgr = np.ascontiguousarray(cv2.cvtColor(top, cv2.COLOR_RGBA2BGR))
    for i, (x, y, _) in enumerate(env.robot_poses):
        u, v = env.top_camera.world_to_pixel(float(x), float(y), TOP_PX)
        cv2.putText(
            top_bgr, str(i), (int(u) + 8, int(v) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2
        )
    row_h = LABEL_H + TILE_PX + PAD
    width = PAD + TOP_PX + PAD + 2 * (TILE_PX + PAD)
    height = max(LABEL_H + TOP_PX + 3 * LABEL_H, n * row_h) + PAD
    canvas = np.full((height, width, 3), BACKGROUND, dtype=np.uint8)
    _label(
        canvas,
        f"top view T ({n} robot{'s' * (n != 1)}, scene_seed {env.cfg.scene_seed})",
        PAD,
        20,
    )
    canvas[LABEL_H : LABEL_H + TOP_PX, PAD : PAD + TOP_PX] = top_bgr
    for k, line in enumerate(LEGEND):
        _label(canvas, line, PAD, LABEL_H + TOP_PX + 20 + 18 * k, 0.4)
    x0 = PAD + TOP_PX + PAD
    for i, agent in enumerate(env.possible_agents):
        y0 = i * row_h
        _label(canvas, f"{agent}: top crop s_T (64x64)", x0, y0 + 20)
        _label(canvas, f"{agent}: first person s_F (64x64)", x0 + TILE_PX + PAD, y0 + 20)
        canvas[y0 + LABEL_H : y0 + LABEL_H + TILE_PX, x0 : x0 + TILE_PX] = _tile(obs[agent]["top"])
        x1 = x0 + TILE_PX + PAD
        canvas[y0 + LABEL_H : y0 + LABEL_H + TILE_PX, x1 : x1 + TILE_PX] = _tile(obs[agent]["fpv"])
    return canvas


def write_preview(cfg: WorldConfig, out: Path, seed: int | None = None) -> Path:
    """Reset a world from ``cfg`` (episode ``seed``) and write its sheet to ``out`` (PNG)."""
    env = MultiRobotEnv(cfg)
    try:
        env.reset(seed=seed)
        sheet = render_sheet(env)
    finally:
        env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise OSError(f"could not write {out}")
    return out
