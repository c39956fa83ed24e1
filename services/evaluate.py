"""The paper's test protocol (docs/paper.md §5, paper §5.3): N episodes from random start poses at
the test epsilon (``exploration.eval_epsilon``, 0.01), successes counted cumulatively (Fig. 8).
With no network it runs the uniform-random policy, the baseline of ``tfd bench learn``. Episode
``k`` starts from ``env.reset(seed=episode_seed(seed, k))`` (common.seeds), so two policies
evaluated with the same ``seed`` face the same start poses."""

from __future__ import annotations

import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from common import config as cfgmod
from common.config import RewardConfig, WorldConfig
from common.model import QNetwork, build_network
from common.seeds import episode_seed
from common.wire import EpisodeEnd
from services.actor.env import MultiRobotEnv
from services.actor.policy import Policy, assemble_policy
from services.actor.rollout import Rollout
from services.actor.telemetry import TelemetryReceiver, TelemetrySink
from services.learner.checkpoint import load_network, read_info

EVAL_SEED = 1_000_000  # far from the training episodes' seeds
FRAMES_EVERY_STEPS = 10  # observation images in a recording


def _every_frames(env_steps: int) -> bool:
    return env_steps % FRAMES_EVERY_STEPS == 0


@dataclass
class EvalResult:
    episodes: int = 0
    successes: int = 0
    cumulative: list[int] = field(default_factory=list)  # successes after each episode (Fig. 8)
    scores: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)

    def add(self, episode: EpisodeEnd) -> None:
        self.episodes += 1
        self.successes += int(episode.success)
        self.cumulative.append(self.successes)
        self.scores.append(episode.score)
        self.steps.append(episode.steps)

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
    recorder: TelemetryReceiver | None = None,
    make_policy: Callable[[MultiRobotEnv, np.random.Generator], Policy] | None = None,
) -> EvalResult:
    """Run ``episodes`` test episodes; ``net=None`` is the uniform-random policy, unless
    ``make_policy`` makes the policy for the test's env (the state-based floor's). With a
    ``recorder``, every pose, some frames and each episode's end are drawn (``--record``)."""
    env = MultiRobotEnv(world, reward)
    rng = np.random.default_rng(seed)
    if make_policy is not None:  # another kind of agent (the state-based floor)
        policy = make_policy(env, rng)
    elif net is None:
        policy = Policy(None, rng)
    else:
        policy = assemble_policy(net, rng, {world.num_robots}).policy
    rollout = Rollout(env, policy, seed_of=lambda k: episode_seed(seed, k))
    if recorder is not None:
        sink = TelemetrySink(env, 0, recorder, _every_frames)
        rollout.sinks.append(sink)
    result = EvalResult()
    try:
        for k in range(episodes):
            episode = None
            while episode is None:
                episode = rollout.step(eps)
            result.add(episode)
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
    config = cfgmod.from_layers([(f"{path} (saved config)", tomllib.loads(info.config_toml))])
    net = build_network(info.variant, device)
    load_network(path, net)
    net.eval()
    return net, config
