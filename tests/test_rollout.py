"""The one rollout loop on the real simulator: what its sinks receive, the policy's two modes,
and reproducible episodes from their seeds."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from common.codec import decompress
from common.config import WorldConfig
from common.model import build_network, load_weights, weights_to_bytes
from common.transition import RobotStep
from common.wire import EpisodeEnd
from services.actor.env import MultiRobotEnv
from services.actor.policy import (
    Policy,
    SwappedNetwork,
    choose_policy_compile,
    compiled_forward,
    eager_forward,
)
from services.actor.rollout import Rollout, Start, Step

WORLD = WorldConfig(num_robots=2, max_steps=12)


class Log:
    """A sink that keeps everything it is given."""

    def __init__(self) -> None:
        self.starts: list[Start] = []
        self.steps: list[Step] = []
        self.ends: list[EpisodeEnd] = []

    def begin(self, start: Start) -> None:
        self.starts.append(start)

    def step(self, step: Step) -> None:
        self.steps.append(step)

    def end(self, episode: EpisodeEnd) -> None:
        self.ends.append(episode)


@pytest.fixture
def env() -> Iterator[MultiRobotEnv]:
    e = MultiRobotEnv(WORLD)
    yield e
    e.close()


def test_sinks_see_each_episode_start_every_robot_step_and_the_summary(env: MultiRobotEnv) -> None:
    log = Log()
    rollout = Rollout(env, Policy(None, np.random.default_rng(0)), [log], codec="zstd")
    episode = None
    while episode is None:
        episode = rollout.step(0.5)
    assert len(log.starts) == 1 and log.ends == [episode]
    assert episode.steps == len(log.steps) <= WORLD.max_steps and episode.robots == 2
    assert [s.env_steps for s in log.steps] == list(range(1, episode.steps + 1))
    for step in log.steps:
        assert [r.robot for r in step.robots] == [0, 1]
        for r, agent in zip(step.robots, env.possible_agents, strict=True):
            assert isinstance(r, RobotStep) and 0 <= r.action < 3
            assert np.array_equal(decompress(r.top, codec="zstd"), step.obs[agent]["top"])
            assert np.array_equal(decompress(r.fpv, codec="zstd"), step.obs[agent]["fpv"])
    rewards = [r.reward for s in log.steps for r in s.robots]
    assert episode.score == pytest.approx(sum(rewards))
    last = log.steps[-1].robots
    assert all(r.ends_episode for r in last)
    assert not any(r.ends_episode for s in log.steps[:-1] for r in s.robots)
    _, fpv = log.starts[0].frames[1]
    assert np.array_equal(decompress(fpv, codec="zstd"), log.starts[0].obs["robot_1"]["fpv"])
    assert not env.agents, "nothing is reset after the episode ends"
    rollout.step(0.5)
    assert len(log.starts) == 2 and log.starts[1].episode == 1
    assert log.starts[1].env_steps == episode.steps


def test_without_a_codec_no_frames_are_compressed(env: MultiRobotEnv) -> None:
    log = Log()
    rollout = Rollout(env, Policy(None, np.random.default_rng(0)), [log])
    rollout.step(1.0)
    assert log.starts[0].frames == [] and log.steps[0].robots == []


def test_the_same_seeds_give_the_same_episodes(env: MultiRobotEnv) -> None:
    def play(seed: int) -> list[list[float]]:
        log = Log()
        rollout = Rollout(
            env, Policy(None, np.random.default_rng(seed)), [log], "zstd",
            seed_of=lambda k: 100 + k,
        )  # fmt: skip
        for _ in range(30):
            rollout.step(1.0)
        return [[r.action + 10 * r.reward for r in s.robots] for s in log.steps]

    assert play(1) == play(1)
    assert play(1) != play(2)


def test_the_policy_is_greedy_at_zero_and_uniform_without_a_network() -> None:
    rng = np.random.default_rng(0)
    net = build_network("tfdueling").eval()
    policy = Policy(net, rng)
    stacks = np.random.default_rng(1).integers(0, 255, (5, 4, 64, 64), dtype=np.uint8)
    q = policy.q_values(stacks, stacks)
    with torch.no_grad():
        direct = net(net.prepare(torch.from_numpy(stacks)), net.prepare(torch.from_numpy(stacks)))
    assert q.shape == (5, 3) and np.allclose(q, direct.numpy(), atol=1e-6)

    class Stacks:
        def batch(self) -> tuple[np.ndarray, np.ndarray]:
            return stacks, stacks

    assert policy.act(Stacks(), 0.0).tolist() == np.argmax(q, axis=1).tolist()  # type: ignore[arg-type]
    uniform = Policy(None, np.random.default_rng(0))
    draws = np.concatenate([uniform.act(Stacks(), 0.0) for _ in range(200)])  # type: ignore[arg-type]
    assert set(np.bincount(draws, minlength=3).tolist()) != {0} and len(set(draws.tolist())) == 3


def test_a_swapped_network_loads_without_waiting_for_a_forward_and_acts_on_whole_ones() -> None:
    """An actor's weights go into the copy no forward uses, which then becomes current: a load
    made while a forward holds the network (paused, say, by the scheduler) neither waits for
    it nor changes what it computes with; the next forward acts on the new weights; a load
    that fails changes nothing."""
    old, new = build_network("tdueling").eval(), build_network("tdueling").eval()
    nets = SwappedNetwork(old)
    policy = Policy(nets, np.random.default_rng(0))
    stacks = np.random.default_rng(1).integers(0, 255, (3, 4, 64, 64), dtype=np.uint8)
    before = policy.q_values(stacks, stacks)
    entered, leave, loaded = threading.Event(), threading.Event(), threading.Event()
    seen: list[np.ndarray] = []

    def paused_forward() -> None:
        with nets.forward() as net:
            entered.set()
            leave.wait(30)
            with torch.no_grad():
                top = net.prepare(torch.from_numpy(stacks))
                seen.append(net(top, top).numpy())

    forward = threading.Thread(target=paused_forward)
    forward.start()
    assert entered.wait(30)

    def load_new() -> None:
        nets.load(lambda net: net.load_state_dict(new.state_dict()))
        loaded.set()

    load = threading.Thread(target=load_new)
    load.start()
    assert loaded.wait(10), "the load waited for the forward"
    leave.set()
    forward.join(30)
    load.join(30)
    assert np.array_equal(seen[0], before)  # the paused forward kept the weights it began with
    after = policy.q_values(stacks, stacks)
    with torch.no_grad():
        top = new.prepare(torch.from_numpy(stacks))
        assert np.array_equal(after, new(top, top).numpy()) and not np.array_equal(after, before)

    def refused(net: torch.nn.Module) -> None:
        raise ValueError("bad weights")

    with pytest.raises(ValueError, match="bad weights"):
        nets.load(refused)
    assert np.array_equal(policy.q_values(stacks, stacks), after)


def test_a_compiled_policy_acts_as_the_eager_one_and_on_weights_loaded_after_it_compiled() -> None:
    """``actor.compile``: the compiled forward gives the eager forward's Q values (to float
    rounding) and actions; both copies of a swapped network run it, and weights loaded into
    them after it compiled are the ones it computes with."""
    nets = SwappedNetwork(build_network("tdueling").eval())
    forward, choice = choose_policy_compile(nets.current, {3}, "fp32", "on")
    assert forward is compiled_forward() and choice.describe() == "compiled (as configured)"
    compiled = Policy(nets, np.random.default_rng(0), forward=forward)
    eager = Policy(nets, np.random.default_rng(0))
    stacks = np.random.default_rng(1).integers(0, 255, (3, 4, 64, 64), dtype=np.uint8)
    before = compiled.q_values(stacks, stacks)
    assert np.allclose(before, eager.q_values(stacks, stacks), atol=1e-5)
    for _ in range(2):  # into the spare copy, then into the first one again
        data = weights_to_bytes(build_network("tdueling"))
        nets.load(lambda net, data=data: load_weights(net, data))  # type: ignore[misc]
        after = compiled.q_values(stacks, stacks)
        assert np.allclose(after, eager.q_values(stacks, stacks), atol=1e-5)
        assert not np.allclose(after, before, atol=1e-3)
        assert compiled.act_on(stacks, stacks, 0.0).tolist() == np.argmax(after, 1).tolist()
        before = after
    auto_forward, auto = choose_policy_compile(nets.current, {3}, "fp32", "auto")
    assert set(auto.ms) == {"eager", "compiled"} and min(auto.ms.values()) > 0
    assert auto_forward is {"eager": eager_forward, "compiled": forward}[auto.precision]
    assert choose_policy_compile(nets.current, {3}, "fp32", "off")[0] is eager_forward


COMPILE_WITHOUT_A_COMPILER = """
from common.config import ConfigError
from common.model import build_network
from services.actor.policy import choose_policy_compile, eager_forward
net = build_network("tdueling").eval()
forward, choice = choose_policy_compile(net, {2}, "fp32", "auto")
assert forward is eager_forward, choice
print(choice.describe())
try:
    choose_policy_compile(net, {2}, "fp32", "on")
except ConfigError as exc:
    print(exc.key, exc)
"""


def test_where_torch_compile_cannot_compile_auto_acts_eagerly_and_on_says_why(
    tmp_path: Path,
) -> None:
    """No C++ compiler (``CXX`` names none, and inductor's cache is empty, so it must build):
    "auto" keeps the eager forward and says so; "on" is a configuration error naming the key
    and the compiler."""
    env = {**os.environ, "CXX": str(tmp_path / "no-such-g++"),
           "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-c", COMPILE_WITHOUT_A_COMPILER],
        capture_output=True, text=True, env=env, timeout=300, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    auto, on = out.stdout.strip().splitlines()
    assert auto == "eager (auto: torch.compile failed)"
    assert on.startswith("actor.compile actor.compile = 'on', but torch.compile failed")
    assert "no-such-g++" in on and "set actor.compile = 'auto' or 'off'" in on
    assert "the policy runs eagerly" in out.stderr  # auto's warning
