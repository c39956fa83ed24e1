"""The multi-robot world of the paper as a PettingZoo ``ParallelEnv``.

Example::

    env = MultiRobotEnv(num_robots=3, seed=7)
    obs, infos = env.reset()
    obs, rewards, terminations, truncations, infos = env.step({a: 0 for a in env.agents})
    obs["robot_0"]["top"].shape  # (64, 64) uint8, one frame: stacks are built by the caller

Agents are ``robot_0 .. robot_{N-1}``; actions ``0`` forward, ``1`` left, ``2`` right. All robots
end together: on success, when the episode's collisions reach ``max_collisions`` (terminations), or
at ``max_steps`` (truncations). ``infos[agent]`` holds ``collision`` ("none", "obstacle", "robot"),
``target_distance`` (m, nearest target), ``at_target``, ``success`` (of the episode so far),
``r_h``, ``step`` and ``collisions`` (the episode's total).

Exact placement, for tests and people (after ``reset``; positions in metres, the floor spans
``[-arena_side_m / 2, arena_side_m / 2]`` on both axes, headings in radians from +x)::

    env.place_robot(0, x=1.0, y=-2.0, heading=math.pi / 2)
    env.place_target(0, x=1.0, y=0.0)
    env.place_moving_obstacle(0, x=-3.0, y=0.0, direction=0.0)
    env.place_static_obstacle(0, x=2.0, y=2.0)   # a whole rock heap or plant
    env.robot_poses, env.target_positions        # read back, [N, 3] and [N, 2]
    obs = env.observe()                          # frames of the scene as it is now
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
import numpy.typing as npt
import pybullet as p
from gymnasium import spaces
from pettingzoo import ParallelEnv

from common.config import ConfigError, RewardConfig, WorldConfig
from services.actor.camera import FirstPersonCamera, Image, TopCamera, to_gray
from services.actor.reward import COLLISION_NAMES, StepReward, step_reward
from services.actor.scene import draw_layout
from services.actor.world import ACTION_NAMES, World

Obs = dict[str, Image]
Observations = dict[str, Obs]
Infos = dict[str, dict[str, Any]]
StepResult = tuple[Observations, dict[str, float], dict[str, bool], dict[str, bool], Infos]


@dataclass(frozen=True)
class Outcome:
    """What one simulator step returned (PettingZoo's five dicts) and how long it took."""

    obs: Observations
    rewards: dict[str, float]
    terms: dict[str, bool]
    truncs: dict[str, bool]
    infos: Infos
    seconds: float


class Simulator(Protocol):
    """What rollouts and telemetry use of a simulator: a :class:`MultiRobotEnv`, or one in a
    process of its own (:class:`~services.actor.simproc.SimEnv`)."""

    cfg: WorldConfig
    possible_agents: list[str]
    agents: list[str]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observations, Infos]: ...
    def step(self, actions: dict[str, int]) -> StepResult: ...
    def close(self) -> None: ...
    @property
    def robot_poses(self) -> npt.NDArray[np.float64]: ...
    @property
    def moving_obstacle_poses(self) -> npt.NDArray[np.float64]: ...
    @property
    def target_positions(self) -> npt.NDArray[np.float64]: ...


def _nothing() -> None:
    pass


class _WorldCopy:
    """A read-only attribute of the env: a copy of one of its world's arrays."""

    def __init__(self, name: str, doc: str) -> None:
        self.name = name
        self.__doc__ = doc + " A copy."

    def __get__(self, env: MultiRobotEnv, owner: type[MultiRobotEnv]) -> npt.NDArray[np.float64]:
        array: npt.NDArray[np.float64] = getattr(env.world, self.name)
        return array.copy()


class MultiRobotEnv(ParallelEnv[str, Obs, int]):
    """N robots share out N targets from images alone (docs/paper.md §1-3)."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "tfdueling_multirobot_v0",
        "render_modes": ["rgb_array"],
    }

    def __init__(
        self,
        config: WorldConfig | None = None,
        reward: RewardConfig | None = None,
        render_mode: str | None = None,
        **fields: Any,
    ) -> None:
        """Build from a :class:`WorldConfig` and/or keyword arguments named like its fields."""
        base = config or WorldConfig()
        names = {f.name for f in dataclasses.fields(WorldConfig)}
        unknown = sorted(set(fields) - names)
        if unknown:
            raise ConfigError(f"MultiRobotEnv: unknown world field(s) {', '.join(unknown)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.cfg = dataclasses.replace(base, **fields)
        self.reward_cfg = reward or RewardConfig()
        self.render_mode = render_mode
        self.possible_agents = [f"robot_{i}" for i in range(self.cfg.num_robots)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        # called before each step's moves and before each camera render (the long calls into
        # PyBullet, which keep the GIL): where the caller lets other work run first (an
        # actor's step loop gives way there to a weights load, services/actor/node.py)
        self.give_way: Callable[[], None] = _nothing
        self.client = int(p.connect(p.DIRECT))
        self.world = World(self.client, self.cfg, draw_layout(self.cfg))
        self.top_camera = TopCamera(self.cfg)
        self.fpv_camera = FirstPersonCamera(self.cfg)
        self._contact_m = self.cfg.target_radius_m + self.cfg.robot_radius_m
        self._rng = np.random.default_rng(self.cfg.seed)
        self._t = 0
        self._collisions = 0
        self._success = False
        self._started = False

    # ----------------------------------------------------------------- PettingZoo API
    @functools.cache  # noqa: B019 - PettingZoo requires the same space object on every call
    def observation_space(self, agent: str) -> spaces.Dict:
        px = self.cfg.image_px
        frame = spaces.Box(0, 255, (px, px), np.uint8)
        return spaces.Dict({"top": frame, "fpv": frame})

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(len(ACTION_NAMES))

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Obs], dict[str, dict[str, Any]]]:
        """New random start poses (and targets, if configured). ``seed`` restarts the stream."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.world.reset(self._rng)
        self.agents = list(self.possible_agents)
        self._t = self._collisions = 0
        self._success = False
        self._started = True
        none = np.zeros(self.cfg.num_robots, dtype=np.int64)
        distance, nearest = self.world.target_distances()
        return self.observe(), self._infos(none, distance, nearest, None)

    def step(
        self, actions: dict[str, int]
    ) -> tuple[
        dict[str, Obs],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """One simultaneous move of every robot; every live agent must have an action."""
        ids = self._check_actions(actions)
        self.give_way()
        self._t += 1
        collision = self.world.step(ids)
        distance, nearest = self.world.target_distances()
        result = step_reward(
            collision, distance, nearest, self._t, self._contact_m, self.reward_cfg
        )
        self._collisions += int(np.count_nonzero(collision))
        self._success = result.success
        terminated = result.success or self._collisions >= self.cfg.max_collisions
        truncated = not terminated and self._t >= self.cfg.max_steps
        agents = self.agents
        obs = self.observe()
        infos = self._infos(collision, distance, nearest, result)
        rewards = {a: float(result.reward[self._index[a]]) for a in agents}
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self) -> Image | None:
        """The colour top view at ``4 * top_render_px`` (for ``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            return None
        return self.top_camera.render(self.client, 4 * self.cfg.top_render_px)[..., :3].copy()

    def close(self) -> None:
        if self.client >= 0 and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = -1

    # ----------------------------------------------------------------- observations
    def observe(self) -> dict[str, Obs]:
        """Render every robot's frames of the scene as it is now."""
        self._require_started("observe")
        self.give_way()
        small = self.top_camera.shrink(to_gray(self.top_camera.render(self.client)))
        obs: dict[str, Obs] = {}
        for agent, (x, y, heading) in zip(
            self.possible_agents, self.world.robot_poses, strict=True
        ):
            top = self.top_camera.crop(small, float(x), float(y))
            self.give_way()
            fpv = to_gray(self.fpv_camera.render(self.client, float(x), float(y), float(heading)))
            obs[agent] = {"top": top, "fpv": fpv}
        return obs

    def _infos(
        self,
        collision: npt.NDArray[np.int64],
        distance: npt.NDArray[np.float64],
        nearest: npt.NDArray[np.int64],
        result: StepReward | None,
    ) -> dict[str, dict[str, Any]]:
        infos: dict[str, dict[str, Any]] = {}
        for agent in self.possible_agents:
            i = self._index[agent]
            infos[agent] = {
                "collision": COLLISION_NAMES[collision[i]],
                "target_distance": float(distance[i]),
                "nearest_target": int(nearest[i]),
                "at_target": bool(distance[i] <= self._contact_m),
                "success": self._success,
                "r_h": float(result.r_h[i]) if result is not None else 0.0,
                "step": self._t,
                "collisions": self._collisions,
            }
        return infos

    # ----------------------------------------------------------------- checks
    def _require_started(self, what: str) -> None:
        if not self._started:
            raise RuntimeError(f"MultiRobotEnv.{what} before reset(): call env.reset() first")
        if self.client < 0:
            raise RuntimeError(f"MultiRobotEnv.{what} after close()")

    def _check_actions(self, actions: dict[str, int]) -> npt.NDArray[np.int64]:
        self._require_started("step")
        if not self.agents:
            raise RuntimeError("MultiRobotEnv.step after the episode ended: call reset()")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"unknown agent(s) {unknown}; agents are {self.possible_agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {missing}: every live agent needs one each step")
        ids = np.zeros(self.cfg.num_robots, dtype=np.int64)
        for agent, action in actions.items():
            if isinstance(action, bool) or not isinstance(action, int | np.integer):
                raise ValueError(f"action of {agent} must be an integer 0-2, got {action!r}")
            if not 0 <= int(action) < len(ACTION_NAMES):
                names = ", ".join(f"{k} {n}" for k, n in enumerate(ACTION_NAMES))
                raise ValueError(f"action of {agent} is {action}; valid actions: {names}")
            ids[self._index[agent]] = int(action)
        return ids

    def _check_index(self, what: str, index: int, count: int) -> None:
        if not 0 <= index < count:
            raise IndexError(f"{what} index {index} out of range: this scene has {count}")

    def _check_xy(self, x: float, y: float, margin: float = 0.0) -> None:
        limit = self.cfg.arena_side_m / 2 - margin
        if not (math.isfinite(x) and math.isfinite(y) and abs(x) <= limit and abs(y) <= limit):
            raise ValueError(f"position ({x}, {y}) is outside the floor (|x|, |y| <= {limit:g} m)")

    # ----------------------------------------------------------------- placement
    def place_robot(self, i: int, x: float, y: float, heading: float) -> None:
        """Put robot ``i`` at (x, y) facing ``heading`` radians; it must not overlap anything."""
        self._require_started("place_robot")
        self._check_index("robot", i, self.cfg.num_robots)
        self._check_xy(x, y)
        old = self.world.robot_poses[i].copy()
        self.world.place_robot(i, x, y, heading)
        hit_obstacle, robots = self.world.robot_blockers(i, x, y)
        if hit_obstacle or robots:
            self.world.place_robot(i, *old)
            what = f"robot(s) {robots}" if robots else "a wall or obstacle"
            raise ValueError(f"robot {i} at ({x}, {y}, {heading:.3f}) would overlap {what}")

    def place_target(self, k: int, x: float, y: float) -> None:
        """Put the centre of target ``k`` at (x, y)."""
        self._check_index("target", k, self.cfg.num_robots)
        self._check_xy(x, y)
        self.world.place_target(k, x, y)

    def place_moving_obstacle(self, k: int, x: float, y: float, direction: float) -> None:
        """Put moving obstacle ``k`` at (x, y), travelling along ``direction`` radians."""
        self._check_index("moving obstacle", k, self.cfg.num_moving_obstacles)
        self._check_xy(x, y)
        self.world.place_moving_obstacle(k, x, y, direction)

    def place_static_obstacle(self, k: int, x: float, y: float) -> None:
        """Move static obstacle ``k`` (rock heaps first, then plants) to centre (x, y)."""
        self._check_index("static obstacle", k, len(self.world.layout.obstacles))
        self._check_xy(x, y)
        self.world.place_obstacle(k, x, y)

    robot_poses = _WorldCopy("robot_poses", "``[N, 3]``: x, y (m) and heading (rad) of each robot.")
    target_positions = _WorldCopy("targets", "``[N, 2]``: target centres.")
    moving_obstacle_poses = _WorldCopy(
        "mover_poses", "``[M, 3]``: x, y and direction of travel of each moving obstacle."
    )
    static_obstacle_positions = _WorldCopy(
        "obstacle_xy", "``[K, 2]``: centres of the rock heaps, then the plants."
    )
