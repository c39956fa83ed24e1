"""The paper's test protocol (SPEC §5): N episodes from random start poses at epsilon = 0.01,
successes counted cumulatively (Fig. 8). With no network it runs the uniform-random policy, the
baseline of ``tfd bench learn``. Episode ``k`` starts from ``env.reset(seed=seed + k)``, so two
policies evaluated with the same ``seed`` face the same start poses.
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TextIO

import numpy as np

from common import config as cfgmod
from common.config import RewardConfig, WorldConfig
from common.exploration import epsilon_greedy
from common.framestack import RobotStacks
from common.model import QNetwork, build
from common.wire import EpisodeEnd, Frames, Poses
from services.actor.env import MultiRobotEnv
from services.actor.telemetry import Observations, frames_of, poses_of
from services.learner.checkpoint import load_network, read_info
from services.learner.update import q_values

EVAL_SEED = 1_000_000  # far from the training episodes' seeds
FRAMES_EVERY_STEPS = 10  # observation images in a recording


class Recorder(Protocol):
    """What ``--record`` draws with (``services.viewer.recorder.RunRecorder``)."""

    def on_poses(self, msg: Poses) -> None: ...
    def on_frames(self, msg: Frames) -> None: ...
    def on_episode(self, msg: EpisodeEnd) -> None: ...


def _record_step(recorder: Recorder, env: MultiRobotEnv, obs: Observations, k: int, t: int) -> None:
    recorder.on_poses(poses_of(env, 0, k, t))
    if t % FRAMES_EVERY_STEPS == 0:
        recorder.on_frames(frames_of(obs, env.possible_agents, 0, k, t))


@dataclass
class EvalResult:
    episodes: int = 0
    successes: int = 0
    cumulative: list[int] = field(default_factory=list)  # successes after each episode (Fig. 8)
    scores: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {
            "episodes": self.episodes,
            "successes": self.successes,
            "success_rate": self.successes / max(self.episodes, 1),
            "cumulative": self.cumulative,
            "mean_score": float(np.mean(self.scores)) if self.scores else 0.0,
            "mean_steps": float(np.mean(self.steps)) if self.steps else 0.0,
        }


def evaluate(
    net: QNetwork | None,
    world: WorldConfig,
    reward: RewardConfig,
    episodes: int,
    eps: float,
    seed: int = EVAL_SEED,
    out: TextIO | None = sys.stderr,
    recorder: Recorder | None = None,
) -> EvalResult:
    """Run ``episodes`` test episodes; ``net=None`` is the uniform-random policy. With a
    ``recorder``, every pose, some frames and each episode's end are drawn (``--record``)."""
    env = MultiRobotEnv(world, reward)
    rng = np.random.default_rng(seed)
    agents = env.possible_agents
    stacks = RobotStacks(agents, world.frame_stack)
    result = EvalResult()
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            stacks.reset(obs)
            score, success, steps, collisions = 0.0, False, 0, 0
            total_steps = sum(result.steps)
            if recorder is not None:
                _record_step(recorder, env, obs, k, total_steps)
            while env.agents:
                if net is None:
                    q = np.zeros((len(agents), 3), np.float32)
                    actions = epsilon_greedy(q, 1.0, rng)
                else:
                    actions = epsilon_greedy(q_values(net, *stacks.batch()), eps, rng)
                obs, rewards, _, _, infos = env.step(
                    {a: int(actions[i]) for i, a in enumerate(agents)}
                )
                stacks.push(obs)
                score += sum(rewards.values())
                success = bool(infos[agents[0]]["success"])
                collisions = int(infos[agents[0]]["collisions"])
                steps += 1
                if recorder is not None:
                    _record_step(recorder, env, obs, k, total_steps + steps)
            result.episodes += 1
            result.successes += int(success)
            result.cumulative.append(result.successes)
            result.scores.append(score)
            result.steps.append(steps)
            if recorder is not None:
                end = EpisodeEnd(
                    0, k, len(agents), score, success, collisions, steps, total_steps + steps
                )
                recorder.on_episode(end)
            if out is not None and (k + 1) % 10 == 0:
                print(
                    f"eval: {k + 1}/{episodes} episodes, {result.successes} successes",
                    file=out,
                    flush=True,
                )
    finally:
        env.close()
    return result


def load_policy(path: Path, device: str = "cpu") -> tuple[QNetwork, cfgmod.Config]:
    """The online network of a checkpoint and the run config saved in it."""
    info = read_info(path)
    config = cfgmod.build([(f"{path} (saved config)", tomllib.loads(info.config_toml))])
    net = build(info.variant, device)
    load_network(path, net)
    net.eval()
    return net, config
