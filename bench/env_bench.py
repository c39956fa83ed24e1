"""``tfd bench env``: environment steps/s against the bare PyBullet calls they cannot avoid.

For each robot count, one world is built and two loops alternate on it, block by block, so both
see the same machine load: the environment (random actions, episodes reset as they end) and the
floor, the same number of bare PyBullet calls per step (one top render, N first-person renders at
fixed poses, one ``stepSimulation``). The figure that matters is the ratio env / bare.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pybullet as p

from common.config import RewardConfig, WorldConfig
from services.actor.camera import render_rgba
from services.actor.env import MultiRobotEnv

DEFAULT_ROBOTS = (2, 3, 4)


@dataclass(frozen=True)
class EnvBenchResult:
    robots: int
    steps_per_s: float
    bare_steps_per_s: float

    @property
    def ratio(self) -> float:
        return self.steps_per_s / self.bare_steps_per_s

    def as_dict(self) -> dict[str, float]:
        return {
            "steps_per_s": round(self.steps_per_s, 2),
            "bare_steps_per_s": round(self.bare_steps_per_s, 2),
            "ratio": round(self.ratio, 4),
        }


Poses = list[npt.NDArray[np.float64]]


def _env_block(env: MultiRobotEnv, rng: np.random.Generator, steps: int) -> tuple[float, Poses]:
    """Time ``steps`` environment steps; also returns the robot poses each step rendered."""
    poses: Poses = []
    start = time.perf_counter()
    for _ in range(steps):
        if not env.agents:
            env.reset()
        actions = {a: int(rng.integers(3)) for a in env.agents}
        env.step(actions)
        poses.append(env.world.robot_poses.copy())
    return time.perf_counter() - start, poses


def _bare_block(env: MultiRobotEnv, poses: Poses) -> float:
    """Time the bare render + physics calls for the same views, one step per entry of ``poses``."""
    client, cfg = env.client, env.cfg
    top = env.top_camera
    fpv = env.fpv_camera
    views = [[fpv.view(float(x), float(y), float(h)) for x, y, h in step] for step in poses]
    start = time.perf_counter()
    for step_views in views:
        render_rgba(client, cfg.top_render_px, top.view, top.proj)
        for view in step_views:
            render_rgba(client, cfg.image_px, view, fpv.proj)
        p.stepSimulation(physicsClientId=client)
    return time.perf_counter() - start


def run_one(cfg: WorldConfig, reward: RewardConfig, steps: int, rounds: int) -> EnvBenchResult:
    env = MultiRobotEnv(cfg, reward)
    try:
        env.reset(seed=cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        _bare_block(env, _env_block(env, rng, 20)[1])  # warm-up
        env_time = bare_time = 0.0
        for _ in range(rounds):
            elapsed, poses = _env_block(env, rng, steps)
            env_time += elapsed
            bare_time += _bare_block(env, poses)
        total = steps * rounds
        return EnvBenchResult(cfg.num_robots, total / env_time, total / bare_time)
    finally:
        env.close()


def run(
    cfg: WorldConfig,
    reward: RewardConfig,
    robots: tuple[int, ...] = DEFAULT_ROBOTS,
    steps: int = 200,
    rounds: int = 5,
    progress: bool = True,
) -> list[EnvBenchResult]:
    """One result per robot count; progress lines go to stderr."""
    results = []
    for n in robots:
        if progress:
            print(f"bench env: {n} robots, {rounds} x {steps} steps each loop ...", file=sys.stderr)
        results.append(run_one(dataclasses.replace(cfg, num_robots=n), reward, steps, rounds))
    return results


def format_table(results: list[EnvBenchResult]) -> str:
    lines = ["robots  env steps/s  bare steps/s  ratio (target >= 0.85)"]
    for r in results:
        lines.append(
            f"{r.robots:>6}  {r.steps_per_s:>11.1f}  {r.bare_steps_per_s:>12.1f}  {r.ratio:>5.3f}"
        )
    return "\n".join(lines)
