"""``tfd bench env``: environment steps/s against the bare PyBullet calls they cannot avoid.

For each robot count (2, 3 and 4 unless --robots says otherwise), one world is built and two loops
alternate on it, block by block, so both see the same machine load: the environment (random
actions, episodes reset as they end) and the floor, the same number of bare PyBullet calls per
step (one top render, N first-person renders at fixed poses, one ``stepSimulation``). It prints
both rates, their ratio env / bare, the figure that matters (target >= 0.85), and the mean time of
a reset.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pybullet as p

from bench import harness
from common.cliargs import add_config_args, resolve
from common.config import MAX_ROBOTS, ConfigError, RewardConfig, WorldConfig
from services.actor.camera import render_rgba
from services.actor.env import MultiRobotEnv
from services.actor.scene import yaw_quaternion
from services.actor.world import ROBOT_Z_M

DEFAULT_ROBOTS = (2, 3, 4)


@dataclass(frozen=True)
class EnvBenchResult:
    robots: int
    steps_per_s: float  # env.step calls per second, resets not included
    bare_steps_per_s: float
    reset_ms: float  # mean time of one env.reset (placement and first render)

    @property
    def ratio(self) -> float:
        return self.steps_per_s / self.bare_steps_per_s

    def as_dict(self) -> dict[str, float]:
        return {
            "steps_per_s": round(self.steps_per_s, 2),
            "bare_steps_per_s": round(self.bare_steps_per_s, 2),
            "ratio": round(self.ratio, 4),
            "reset_ms": round(self.reset_ms, 2),
        }


Poses = list[npt.NDArray[np.float64]]


@dataclass
class EnvBlock:
    """Time spent in ``step`` and in ``reset``, and the robot poses each step rendered."""

    step_s: float = 0.0
    reset_s: float = 0.0
    resets: int = 0
    poses: Poses = field(default_factory=list)


def _env_block(env: MultiRobotEnv, rng: np.random.Generator, steps: int) -> EnvBlock:
    """Run ``steps`` steps with random actions, resetting as episodes end."""
    block = EnvBlock()
    clock = time.perf_counter
    for _ in range(steps):
        if not env.agents:
            t0 = clock()
            env.reset()
            block.reset_s += clock() - t0
            block.resets += 1
        actions = {a: int(rng.integers(3)) for a in env.agents}
        t0 = clock()
        env.step(actions)
        block.step_s += clock() - t0
        block.poses.append(env.world.robot_poses.copy())
    return block


def _bare_block(env: MultiRobotEnv, poses: Poses) -> float:
    """Time the bare render + physics calls for the same views, one step per entry of ``poses``."""
    client, cfg = env.client, env.cfg
    top = env.top_camera
    fpv = env.fpv_camera
    views = [[fpv.view(float(x), float(y), float(h)) for x, y, h in step] for step in poses]
    bodies = env.world.scene.robots
    placements = [[((x, y, ROBOT_Z_M), yaw_quaternion(h)) for x, y, h in step] for step in poses]
    start = time.perf_counter()
    for step_views, step_placements in zip(views, placements, strict=True):
        for body, (pos, orn) in zip(bodies, step_placements, strict=True):
            p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=client)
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
        _bare_block(env, _env_block(env, rng, 20).poses)  # warm-up
        env_time = bare_time = reset_time = 0.0
        resets = 0
        for _ in range(rounds):
            block = _env_block(env, rng, steps)
            env_time += block.step_s
            reset_time += block.reset_s
            resets += block.resets
            bare_time += _bare_block(env, block.poses)
        total = steps * rounds
        reset_ms = 1000 * reset_time / max(resets, 1)
        return EnvBenchResult(cfg.num_robots, total / env_time, total / bare_time, reset_ms)
    finally:
        env.close()


def measure(
    cfg: WorldConfig,
    reward: RewardConfig,
    robots: tuple[int, ...],
    steps: int,
    rounds: int,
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
    lines = ["robots  env steps/s  bare steps/s  ratio (target >= 0.85)  reset ms"]
    for r in results:
        lines.append(
            f"{r.robots:>6}  {r.steps_per_s:>11.1f}  {r.bare_steps_per_s:>12.1f}  "
            f"{r.ratio:>22.3f}  {r.reset_ms:>8.1f}"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    default = " ".join(map(str, DEFAULT_ROBOTS))
    parser.add_argument(
        "--robots", type=int, nargs="+", metavar="N", help=f"robot counts to measure ({default})"
    )
    parser.add_argument("--steps", type=int, default=200, help="steps per timed block (200)")
    parser.add_argument("--rounds", type=int, default=5, help="alternating blocks per loop (5)")
    harness.add_json_args(parser)
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    config = resolve(args)
    robots = tuple(args.robots) if args.robots else DEFAULT_ROBOTS
    for n in robots:
        if not 1 <= n <= MAX_ROBOTS:
            raise ConfigError(f"--robots {n}: must be between 1 and {MAX_ROBOTS}")
    results = measure(config.world, config.reward, robots, args.steps, args.rounds)
    if args.json:
        out = {
            "robots": {str(r.robots): r.as_dict() for r in results},
            "settings": {"steps": args.steps, "rounds": args.rounds},
        }
        harness.print_json(out, args)
    else:
        print(format_table(results))
    return 0
