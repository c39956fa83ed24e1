"""An actor's simulators in a process of their own (``actor.overlap``), so that they step while
the actor's policy runs, on another core.

PyBullet keeps the GIL while it steps and renders, so a second thread in the actor's process
cannot step simulators while the forward runs (measured: slower than no overlap at all). Here
the K :class:`~services.actor.env.MultiRobotEnv` s live in a child process, one request at a
time, in order; the actor sends a group's actions, runs the other group's forward, and reads
the results when it needs them (:class:`~services.actor.vector.Rollouts`).

The pipe is a Unix socket pair, each message a 4-byte length and a msgpack map (frames as raw
bytes): no pickle, and nothing the child sends is trusted beyond its shape. The child ignores
SIGINT and SIGTERM: its parent decides when it ends (``close``), and it ends by itself when the
parent's end of the socket closes (the parent died, even by SIGKILL).

Example::

    sims = SimProcess(config.world, config.reward, envs=4, nice=10)
    env = sims.envs[0]                       # the MultiRobotEnv interface the rollouts use
    obs, infos = env.reset(seed=1)
    ticket = sims.send_step([0, 1], [actions0, actions1])
    ... the policy runs meanwhile ...
    outcomes = sims.wait(ticket)             # one Outcome per simulator, in order
    sims.close()
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from common.config import RewardConfig, WorldConfig
from services.actor.env import Infos, MultiRobotEnv, Observations, Outcome, StepResult

START_TIMEOUT_S = 120.0  # building K simulators (each ~0.3 s) on a busy host
CLOSE_TIMEOUT_S = 5.0
_LENGTH = struct.Struct("<I")
# the poses a result carries (telemetry draws them), by their columns: x, y (and heading)
POSES = {"robot_poses": 3, "moving_obstacle_poses": 3, "target_positions": 2}


class SimProcessError(RuntimeError):
    """The simulator process died, or answered what a simulator could not have."""


def _pack(msg: dict[str, Any]) -> bytes:
    body: bytes = msgpack.packb(msg, default=_plain, use_bin_type=True)
    return _LENGTH.pack(len(body)) + body


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot send a {type(value).__name__} to or from the simulator process")


def _read(sock: socket.socket, n: int) -> bytes | None:
    parts, left = [], n
    while left:
        part = sock.recv(left)
        if not part:
            return None
        parts.append(part)
        left -= len(part)
    return b"".join(parts)


def _receive(sock: socket.socket) -> dict[str, Any] | None:
    """The next message, or None at the end of the stream."""
    head = _read(sock, _LENGTH.size)
    if head is None:
        return None
    body = _read(sock, _LENGTH.unpack(head)[0])
    if body is None:
        return None
    msg = msgpack.unpackb(body, raw=False)
    if not isinstance(msg, dict):
        raise SimProcessError(f"a simulator message is a {type(msg).__name__}, not a map")
    return msg


class SimEnv:
    """One simulator of a :class:`SimProcess`, with the part of
    :class:`~services.actor.env.MultiRobotEnv`'s interface that rollouts and telemetry use;
    its state (``agents``, the poses) is that of the last result taken from the process."""

    def __init__(self, process: SimProcess, k: int, agents: list[str], cfg: WorldConfig) -> None:
        self._process = process
        self.k = k
        self.cfg = cfg
        self.possible_agents = list(agents)
        self.agents: list[str] = []
        self._poses: dict[str, npt.NDArray[np.float64]] = {}
        self._began: dict[str, Any] | None = None  # the process's reset after the last step

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observations, Infos]:
        """A new episode: the one the process began when the last step ended an episode
        (:meth:`SimProcess.send_step` with ``reset``), where no seed is asked for; else one
        reset now."""
        began, self._began = self._began, None
        reply = began if began is not None and seed is None else self._process.call(
            {"op": "reset", "k": self.k, "seed": seed}
        )  # fmt: skip
        out = self._take(reply)
        return out.obs, out.infos

    def step(self, actions: dict[str, int]) -> StepResult:
        ids = [int(actions[a]) for a in self.possible_agents]
        out = self._process.wait(self._process.send_step([self.k], [ids]))[0]
        return out.obs, out.rewards, out.terms, out.truncs, out.infos

    def close(self) -> None:
        """The process's (:meth:`SimProcess.close`) closes every simulator."""

    @property
    def robot_poses(self) -> npt.NDArray[np.float64]:
        return self._poses["robot_poses"].copy()

    @property
    def moving_obstacle_poses(self) -> npt.NDArray[np.float64]:
        return self._poses["moving_obstacle_poses"].copy()

    @property
    def target_positions(self) -> npt.NDArray[np.float64]:
        return self._poses["target_positions"].copy()

    def _take(self, r: dict[str, Any]) -> Outcome:
        """Check one simulator's result, make it this env's state and return it."""
        try:
            n, px = len(self.possible_agents), self.cfg.image_px
            frames = np.frombuffer(r["frames"], np.uint8).reshape(n, 2, px, px)
            obs = {a: {"top": frames[i, 0], "fpv": frames[i, 1]}
                   for i, a in enumerate(self.possible_agents)}  # fmt: skip
            poses = {
                name: np.frombuffer(r[name], np.float64).reshape(-1, width)
                for name, width in POSES.items()
            }
            out = Outcome(
                obs, dict(r["rewards"]), dict(r["terms"]), dict(r["truncs"]), dict(r["infos"]),
                float(r["seconds"]),
            )  # fmt: skip
            agents = [str(a) for a in r["agents"]]
            began = r.get("reset")
            if began is not None and (not isinstance(began, dict) or agents):
                raise TypeError("a reset after a step whose episode did not end")
        except (KeyError, TypeError, ValueError) as exc:
            raise SimProcessError(f"simulator {self.k}: a malformed result ({exc})") from exc
        self.agents = agents
        self._poses = poses
        self._began = began
        return out


class SimProcess:
    """K simulators in a child process (the module says how); not thread-safe: one thread
    sends and waits (the actor's step loop)."""

    def __init__(self, world: WorldConfig, reward: RewardConfig, envs: int, nice: int = 0) -> None:
        mine, theirs = socket.socketpair()
        self._sock = mine
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "services.actor.simproc", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            stdout=2,  # PyBullet prints to stdout: keep the actor's stdout its own (its counters)
            env={**os.environ, "PYTHONPATH": _here_on_path()},
        )
        theirs.close()
        self._next = 0  # the ticket of the next request
        self._done = 0  # requests whose reply was read
        self._replies: dict[int, dict[str, Any]] = {}  # read, not yet waited for
        self._sock.settimeout(START_TIMEOUT_S)
        init = {"world": dataclasses.asdict(world), "reward": dataclasses.asdict(reward),
                "envs": envs, "nice": nice}  # fmt: skip
        reply = self.call(init)
        self._sock.settimeout(None)
        agents = [str(a) for a in reply.get("agents", ())]
        self.envs = [SimEnv(self, k, agents, world) for k in range(envs)]

    @property
    def pid(self) -> int:
        return self._proc.pid

    def send_step(
        self, ks: Sequence[int], actions: Sequence[npt.ArrayLike], reset: bool = False
    ) -> int:
        """Ask for one step of simulators ``ks`` with ``actions`` (one list per simulator, one
        action per robot); the ticket to :meth:`wait` on. With ``reset``, a simulator whose
        episode that step ends is reset at once, on the simulator's own stream (``seed=None``),
        and its :meth:`SimEnv.reset` with no seed takes that reset instead of asking for one:
        the process never waits for the actor between an episode and the next. The step's
        ``seconds`` then count the reset too."""
        acts = [np.asarray(row, np.int64).tolist() for row in actions]
        msg = {"op": "step", "ks": [int(k) for k in ks], "actions": acts, "reset": reset}
        return self._send(msg)

    def wait(self, ticket: int) -> list[Outcome]:
        """The outcomes of the step ``ticket`` asked for (the simulators' state is now theirs)."""
        reply = self._reply(ticket)
        steps = reply.get("steps")
        ks = reply.get("ks")
        if not isinstance(steps, list) or not isinstance(ks, list) or len(steps) != len(ks):
            raise SimProcessError("a step's reply has no results")
        return [self.envs[k]._take(r) for k, r in zip(ks, steps, strict=True)]

    def call(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Send ``msg`` and wait for its reply. The replies of the requests before it are read
        first (kept for their :meth:`wait`), so the time a caller measures around a call (a
        rollout's reset) is that call's own, not that of the steps queued before it."""
        if self._next > self._done:
            self._reply(self._next - 1, keep=True)
        return self._reply(self._send(msg))

    def close(self) -> None:
        """Ask the process to end, and kill it if it does not within a few seconds."""
        if self._proc.poll() is None:
            with contextlib.suppress(OSError):
                self._sock.sendall(_pack({"op": "close"}))
            try:
                self._proc.wait(CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._sock.close()

    def _send(self, msg: dict[str, Any]) -> int:
        try:
            self._sock.sendall(_pack(msg))
        except OSError as exc:
            raise self._died(f"could not be sent a request ({exc})") from exc
        self._next += 1
        return self._next - 1

    def _reply(self, ticket: int, keep: bool = False) -> dict[str, Any]:
        while ticket not in self._replies:
            try:
                msg = _receive(self._sock)
            except ConnectionResetError:
                msg = None
            except (OSError, ValueError, msgpack.UnpackException) as exc:
                raise self._died(f"sent what could not be read ({exc})") from exc
            if msg is None:
                raise self._died("closed its end")
            self._replies[self._done] = msg
            self._done += 1
        reply = self._replies[ticket] if keep else self._replies.pop(ticket)
        if "error" in reply and not keep:
            raise SimProcessError(f"simulator process (pid {self.pid}): {reply['error']}")
        return reply

    def _died(self, what: str) -> SimProcessError:
        try:
            code = self._proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        how = "is running" if code is None else f"exited with code {code}"
        return SimProcessError(f"the simulator process (pid {self.pid}) {what}; it {how}")


def _here_on_path() -> str:
    """PYTHONPATH with this checkout first, so ``-m services.actor.simproc`` finds it."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    rest = os.environ.get("PYTHONPATH")
    return root if not rest else f"{root}{os.pathsep}{rest}"


# ----------------------------------------------------------------- the child
def _result(env: MultiRobotEnv, r: tuple[Any, ...], seconds: float) -> dict[str, Any]:
    obs = r[0]
    frames = np.stack([np.stack([obs[a]["top"], obs[a]["fpv"]]) for a in env.possible_agents])
    out: dict[str, Any] = {
        "frames": np.ascontiguousarray(frames, np.uint8).tobytes(),
        "rewards": r[1], "terms": r[2], "truncs": r[3], "infos": r[4],
        "seconds": seconds, "agents": list(env.agents),
    }  # fmt: skip
    for name in POSES:
        out[name] = np.ascontiguousarray(getattr(env, name), np.float64).tobytes()
    return out


def _reset(env: MultiRobotEnv, seed: int | None) -> dict[str, Any]:
    start = time.perf_counter()
    obs, infos = env.reset(seed=seed)
    none = dict.fromkeys(env.possible_agents, 0.0)
    no = dict.fromkeys(env.possible_agents, False)
    return _result(env, (obs, none, no, no, infos), time.perf_counter() - start)


def _serve(sock: socket.socket) -> int:
    init = _receive(sock)
    if init is None:
        return 0
    os.nice(int(init.get("nice", 0)))
    world, reward = WorldConfig(**init["world"]), RewardConfig(**init["reward"])
    envs = [MultiRobotEnv(world, reward) for _ in range(int(init["envs"]))]
    sock.sendall(_pack({"agents": envs[0].possible_agents}))
    while (msg := _receive(sock)) is not None:
        op = msg.get("op")
        if op == "close":
            break
        try:
            if op == "step":
                steps = []
                for k, acts in zip(msg["ks"], msg["actions"], strict=True):
                    env = envs[k]
                    start = time.perf_counter()
                    r = env.step(dict(zip(env.possible_agents, acts, strict=True)))
                    steps.append(_result(env, r, time.perf_counter() - start))
                    if msg.get("reset") and not env.agents:  # its episode ended: begin the next
                        steps[-1]["reset"] = _reset(env, None)
                        steps[-1]["seconds"] += steps[-1]["reset"]["seconds"]
                reply: dict[str, Any] = {"ks": msg["ks"], "steps": steps}
            elif op == "reset":
                reply = _reset(envs[msg["k"]], msg["seed"])
            else:
                reply = {"error": f"no such request: {op!r}"}
        except Exception as exc:  # the parent says what failed; this process goes on
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        sock.sendall(_pack(reply))
    for env in envs:
        env.close()
    return 0


def main(argv: Sequence[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends it (close, or its death)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with socket.socket(fileno=int(argv[0])) as sock:
        return _serve(sock)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
