"""An actor's simulators in a process of their own (actor.overlap): the same streams as in the
actor's process, errors that say what, and a child that never outlives its parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common.config import RewardConfig, WorldConfig
from common.model import build_network
from common.wire import EpisodeEnd
from services.actor.env import MultiRobotEnv, Simulator
from services.actor.policy import Policy
from services.actor.rollout import Rollout, Start, Step
from services.actor.simproc import SimProcess, SimProcessError
from services.actor.vector import Rollouts

WORLD = WorldConfig(num_robots=2, max_steps=12)  # episodes end (and reset) within the test


@pytest.fixture
def sims() -> Iterator[SimProcess]:
    process = SimProcess(WORLD, RewardConfig(), envs=2)
    try:
        yield process
    finally:
        process.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is dead: only its exit code is left
        return f.read().split(")")[-1].split()[0] != "Z"


class Record:
    """Per simulator: each step's actions, rewards, ends and a frame checksum."""

    def __init__(self) -> None:
        self.steps: list[tuple[object, ...]] = []
        self.starts = 0

    def begin(self, start: Start) -> None:
        self.starts += 1
        self.steps.append(("begin", _frames(start.obs)))

    def step(self, step: Step) -> None:
        robots = tuple((r.action, r.reward, r.terminal, r.truncated) for r in step.robots)
        self.steps.append((robots, _frames(step.obs), sorted(step.infos["robot_0"].items())))

    def end(self, episode: EpisodeEnd) -> None:
        self.steps.append(("end", episode.score, episode.steps, episode.success))


def _frames(obs: dict[str, dict[str, np.ndarray]]) -> tuple[bytes, ...]:
    return tuple(obs[a][v].tobytes() for a in sorted(obs) for v in ("top", "fpv"))


def _seeds(k: int) -> Callable[[int], int]:
    return lambda episode: 100 * k + episode


def _streams(overlap: bool, steps: int, seeded: bool) -> tuple[list[Record], list[int], int]:
    """Two simulators under one greedy policy (eps 0: actions follow from the frames alone);
    each episode ``seeded`` (``seed_of``), or on each simulator's own stream, seeded once at
    the start, as an actor's are (then the process begins each next episode itself). Also how
    many resets the rollouts asked of the process after their first episodes."""
    torch.manual_seed(0)
    net = build_network("tfdueling").eval()
    policy = Policy(net, np.random.default_rng(0))
    process = SimProcess(WORLD, RewardConfig(), envs=2) if overlap else None
    envs: list[Simulator] = (
        list(process.envs) if process else [MultiRobotEnv(WORLD, RewardConfig()) for _ in range(2)]
    )
    records = [Record(), Record()]
    for k, env in enumerate(envs):
        if not seeded:
            env.reset(seed=100 * k)
    rollouts = Rollouts(
        [
            Rollout(env, policy, [records[k]], codec="lz4", seed_of=_seeds(k) if seeded else None)
            for k, env in enumerate(envs)
        ],
        policy,
        process,
    )
    assert rollouts.overlap is overlap
    asked: list[object] = []
    try:
        rollouts.begin()
        if process is not None:
            call = process.call

            def counted(msg: dict[str, Any]) -> dict[str, Any]:
                asked.append(msg["op"])
                return call(msg)

            process.call = counted  # type: ignore[method-assign]
        for _ in range(steps):
            rollouts.step(0.0)
    finally:
        rollouts.close()
        for env in envs:
            env.close()
    return records, [r.counters.env_steps for r in rollouts.rollouts], asked.count("reset")


@pytest.mark.parametrize("seeded", [True, False], ids=["seeded", "own-stream"])
def test_simulators_in_their_own_process_give_the_streams_of_the_actors_own(
    seeded: bool,
) -> None:
    """Overlapped (group 0's next step asked for before group 1's results are read), each
    simulator's stream is the one it has stepped in the actor's process, episode ends and
    resets included: the same frames, actions, rewards, infos; on the simulators' own streams
    the process begins each next episode itself, as the actor's own reset would."""
    apart, counted_apart, resets = _streams(True, 30, seeded)
    here, counted_here, _ = _streams(False, 30, seeded)
    assert counted_apart == counted_here == [30, 30]
    for k in range(2):
        assert apart[k].starts >= 2, "no episode ended: the reset path went untested"
        # overlapped, group 0's next episode may begin within the last step (its next step
        # is asked for then), and unoverlapped within the step after it, which never comes
        same, extra = apart[k].steps[: len(here[k].steps)], apart[k].steps[len(here[k].steps) :]
        assert same == here[k].steps, f"simulator {k}'s stream differs"
        assert [s[0] for s in extra] in ([], ["begin"]) and (not extra or k == 0)
    assert apart[0].steps != apart[1].steps  # two streams, not one twice
    assert resets == (sum(r.starts for r in apart) - 2 if seeded else 0)


def test_a_simulator_error_is_named_and_the_process_goes_on(sims: SimProcess) -> None:
    env = sims.envs[1]
    env.reset(seed=3)
    with pytest.raises(SimProcessError, match=r"simulator process \(pid \d+\): ValueError: .*7"):
        env.step({"robot_0": 7, "robot_1": 0})
    obs, rewards, *_ = env.step({"robot_0": 0, "robot_1": 1})
    assert set(rewards) == {"robot_0", "robot_1"} and obs["robot_1"]["fpv"].shape == (64, 64)
    assert env.robot_poses.shape == (2, 3) and env.target_positions.shape == (2, 2)


def test_a_killed_simulator_process_is_reported_at_the_next_step(sims: SimProcess) -> None:
    sims.envs[0].reset(seed=1)
    os.kill(sims.pid, signal.SIGTERM)  # ignored: its parent decides when it ends
    time.sleep(0.3)
    assert sims.wait(sims.send_step([0], [[0, 0]]))[0].rewards
    os.kill(sims.pid, signal.SIGKILL)
    with pytest.raises(SimProcessError, match=r"\(pid \d+\) .*exited with code -9"):
        sims.wait(sims.send_step([0], [[0, 0]]))


def test_the_simulator_process_ends_with_its_parent_even_on_sigkill(tmp_path: Path) -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent("""
            import sys, time
            from common.config import RewardConfig, WorldConfig
            from services.actor.simproc import SimProcess
            sims = SimProcess(WorldConfig(), RewardConfig(), envs=2)
            print(sims.pid, flush=True)
            time.sleep(600)
        """)],
        stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1],
    )  # fmt: skip
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), f"simulator process {child} outlived its parent"
    finally:
        parent.kill()


def test_one_simulator_in_the_process_steps_unoverlapped_and_close_ends_the_process() -> None:
    process = SimProcess(WORLD, RewardConfig(), envs=1)
    policy = Policy(None, np.random.default_rng(0))
    record = Record()
    rollouts = Rollouts([Rollout(process.envs[0], policy, [record])], policy, process)
    assert not rollouts.overlap
    rollouts.begin()
    for _ in range(5):
        rollouts.step(1.0)
    assert rollouts.counters.env_steps == 5 and record.starts == 1
    pid = process.pid
    rollouts.close()
    assert not _alive(pid)
