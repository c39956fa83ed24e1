"""``tfd bench e2e``: the distributed system against its parts, in one run.

- Actors: env steps/s of 1 and then 2 ``tfd actor`` processes stepping through a real
  ``tfd replay`` (acknowledged inserts, rate limiter off), each against the bare simulator loop
  (``MultiRobotEnv.step`` with random actions, no policy, no network) measured in this process;
  and where one actor's step goes (simulator, policy forward, the rest), from its counters,
  with the forward alone timed by batch size and precision on ``actor.device`` (a GPU with
  ``--set actor.device=cuda``; a device torch does not see is refused before anything starts).
- Simulators per actor (--envs): one actor with K simulators, overlap off and on. Off, where
  this process may use two cores, the actor (with its threads) is held to one core and the
  bare simulator steps on another at the same time, at the step loop's priority: both see the
  same moment of a shared machine, so its drift does not land in the ratio. On (the actor needs
  both cores) and on a one-core machine, the bare simulator is timed just before and after it.
  K bare simulators stepped in turn are timed the same way (beside: in rounds alternating with
  the one), so the report shows what K simulators cost in one process apart from the actor.
- Learner: updates/s on batches prefetched from the replay service against updates on resident
  tensors, alternating one update at a time.
- Weights: a full-size network published as the learner publishes it (float32 on
  ``tfd/<run>/weights``, bfloat16 on ``weights/bf16`` for actors acting in bf16) until every
  actor's status reports it applied; the time is the actor's own (its status says when, on the
  wall clock this process shares), so polling the statuses is not counted.
- Fresh experience under back-pressure (--lag-seconds each; 0 skips it): a real replay with the
  rate limiter on, a real learner and 1, then 2 actors, each for a fixed wall time: the
  learner's policy lag, each actor's resends, duplicates, drops and time held back, the
  replay's duplicates. Targets: p95 lag <= 3 versions and <= 10 s, no resends, no duplicates.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from bench import e2e_lag, harness
from bench.e2e_forward import policy_ms_per_sample, say
from bench.e2e_parts import (
    WEIGHTS_TRIALS,
    WeightsTimes,
    describe_sizes,
    learner_seconds,
    weights_applied,
    weights_text,
)
from common.bus import ReplayClient
from common.cliargs import add_config_args, config_flags, config_given, resolve
from common.config import Config
from common.cpu import lower_priority, nice_now
from common.precision import torch_device
from common.wire import Keys
from services.actor.env import MultiRobotEnv

if TYPE_CHECKING:
    pass

RUN = "bench-e2e"
ERROR_LINES = 15  # of a failed bench actor's log, in the error
COMPILED = {0.0: "", 1.0: " (compiled)"}
BASELINES = {  # how envs_figures timed a baseline, for the report
    "beside": "stepping on another core meanwhile (the actor held to one)",
    "around": "measured just before and after it",
}


@dataclass
class EnvsFigure:
    """One actor with K simulators: its env steps/s, the bare simulator's (its baseline), K bare
    simulators' stepped in turn (timed as the baseline) and how the baseline was timed."""

    rate: float
    bare: float
    bare_k: float
    how: str


@dataclass
class E2EBench:
    bare_steps_per_s: float
    actor_steps_per_s: dict[str, list[float]]  # "1" / "2" actors -> each actor's rate
    actor_ratio: dict[str, float]  # the slowest actor / bare
    # one actor alone: env / policy / other ms per step; "overlap" 1.0 where they ran at once
    # (then "other" is the time the simulators waited, beyond their own); "compiled" 1.0 where
    # its forward was (actor.compile)
    actor_step_ms: dict[str, float]
    actor_ratio_bound: float  # env / (env + policy): the best a CPU forward allows (1: overlap)
    learner_fed_updates_per_s: float
    learner_resident_updates_per_s: float
    learner_ratio: float
    weights_ms: list[float]  # publish -> applied by every actor, per trial
    weights_first_ms: float  # the same for the first publication, as the actors start
    weights_arrived_ms: list[float]  # publish -> reached every actor, per trial (the network)
    weights_bytes: dict[str, int]  # the payload by the dtype the actors took
    # the actor's forward alone, one thread, per robot: setting -> {batch: ms per sample}
    policy_ms_per_sample: dict[str, dict[str, float]]
    lag: dict[str, e2e_lag.LagRun] = field(default_factory=dict)  # "1" / "2" actors; {}: skipped
    # one actor with K simulators: "K/overlap" -> robot steps/s over the bare simulator's
    envs_ratio: dict[str, float] = field(default_factory=dict)
    envs_robot_steps_per_s: dict[str, float] = field(default_factory=dict)
    envs_bare_steps_per_s: dict[str, float] = field(default_factory=dict)  # each one's baseline
    # how each baseline was timed: "beside" (at the same time, on another core; the actor held
    # to one) or "around" (just before and just after the actor)
    envs_baseline: dict[str, str] = field(default_factory=dict)
    # K bare simulators stepped in turn, timed as the baseline: steps/s of each (what K of them
    # cost in one process, before any actor's work)
    envs_bare_k_steps_per_s: dict[str, float] = field(default_factory=dict)
    policy_device: str = "cpu"  # where policy_ms_per_sample was timed (actor.device)

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["lag"] = {n: r.as_dict() for n, r in self.lag.items()}
        return out


def _common(root: str, port: int) -> list[str]:
    return ["--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
            "--set", f"network.connect={harness.loopback(port)}"]  # fmt: skip


def _bare_step(env: MultiRobotEnv, rng: np.random.Generator) -> None:
    """One step of the bare simulator loop: random actions, a reset at each episode's end."""
    if not env.agents:
        env.reset()
    env.step({a: int(rng.integers(3)) for a in env.agents})


def bare_rate(
    config: Config, steps: int | None, halt: threading.Event | None = None, envs: int = 1
) -> float:
    """The bare simulator loop's env steps/s over ``steps`` steps, or (``None``) until ``halt``
    is set: of one simulator, or of ``envs`` stepped in turn as an actor steps them (each
    simulator's step counts one)."""
    sims = [MultiRobotEnv(config.world, config.reward) for _ in range(envs)]
    rng = np.random.default_rng(0)
    try:
        for k, env in enumerate(sims):
            env.reset(seed=k)
        done, start = 0, time.perf_counter()
        while done != steps and not (halt is not None and halt.is_set()):
            _bare_step(sims[done % envs], rng)
            done += 1
        return done / (time.perf_counter() - start)
    finally:
        for env in sims:
            env.close()


ROUND_STEPS = 80  # env steps per round of BareBeside: one simulator, then K in turn


class BareBeside:
    """The bare simulator loop on a thread of its own, held to ``cpu`` and at ``nice`` above
    this process's priority (an actor's step loop runs there, ``actor.step_nice``), stepping
    from :meth:`start` until :meth:`stop`, which returns its steps/s: of one simulator (the
    baseline), and of ``envs`` simulators stepped in turn, as an actor steps them, in rounds
    of :data:`ROUND_STEPS` alternating with it. The second figure is what K of them cost in
    one process before any actor's work: less per step than one, the Python per step being
    the same (most likely one simulator's working set stays in the core's caches from one
    step to the next and K simulators' do not)."""

    def __init__(self, config: Config, cpu: int, nice: int, envs: int = 1) -> None:
        self._config, self._cpu, self._nice, self._envs = config, cpu, nice, envs
        self._halt = threading.Event()
        self._rates = (0.0, 0.0)
        self._failed: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="bare-simulator", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> tuple[float, float]:
        """(one simulator's steps/s, ``envs`` simulators' in turn, per simulator step)."""
        self._halt.set()
        self._thread.join()
        if self._failed is not None:
            raise RuntimeError("the bare simulator loop failed") from self._failed
        return self._rates

    def _run(self) -> None:
        try:
            os.sched_setaffinity(0, {self._cpu})  # this thread only
            lower_priority(nice_now(), self._nice, "the bare simulator loop")
            self._rates = self._alternate()
        except BaseException as exc:  # stop() raises it in the measuring thread
            self._failed = exc

    def _alternate(self) -> tuple[float, float]:
        sims = [MultiRobotEnv(self._config.world, self._config.reward) for _ in range(self._envs)]
        rng = np.random.default_rng(0)
        try:
            for k, env in enumerate(sims):
                env.reset(seed=k)
            done, spent = [0, 0], [0.0, 0.0]
            while not self._halt.is_set():
                for g, group in enumerate((sims[:1], sims)):
                    start = time.perf_counter()
                    for n in range(ROUND_STEPS):
                        if self._halt.is_set():
                            break
                        _bare_step(group[n % len(group)], rng)
                        done[g] += 1
                    spent[g] += time.perf_counter() - start
            one, many = (n / t if t > 0 else 0.0 for n, t in zip(done, spent, strict=True))
            return one, many
        finally:
            for env in sims:
                env.close()


def actors_rates(
    config_args: list[str], root: str, port: int, actors: int, steps: int,
    cpu: int | None = None,
) -> list[dict[str, float]]:  # fmt: skip
    """Each actor's final counters (``tfd actor`` prints them as JSON at exit); held to ``cpu``
    if given. Each actor's log goes to a file under ``root`` (a pipe nobody reads while the
    others run could fill and stall it).

    Raises:
        RuntimeError: an actor printed no counters (it failed): its exit status and the end of
            its log.
    """
    argvs = [
        harness.tfd_argv(
            "actor", "--id", str(k), "--steps", str(steps), *config_args, *_common(root, port)
        )
        for k in range(actors)
    ]
    logs = [Path(root) / f"bench-actor-{k}.log" for k in range(actors)]
    procs = []
    for argv, log_path in zip(argvs, logs, strict=True):
        with open(log_path, "wb") as log_file:  # the child keeps its own descriptor
            procs.append(
                subprocess.Popen(
                    argv if cpu is None else harness.held_to(argv, [cpu]),
                    stdout=subprocess.PIPE,
                    stderr=log_file,
                )
            )
    every = []
    for p, log_path in zip(procs, logs, strict=True):
        out, _ = p.communicate(timeout=600)
        lines = out.decode().strip().splitlines()
        if p.returncode != 0 or not lines:
            tail = log_path.read_text(errors="replace").strip().splitlines()[-ERROR_LINES:]
            raise RuntimeError(
                f"a bench actor exited with status {p.returncode} and no counters; the end of "
                f"its log ({log_path}):\n" + "\n".join(tail)
            )
        every.append(json.loads(lines[-1]))
    return every


def envs_figures(
    config: Config, config_args: list[str], root: str, port: int, steps: int,
    envs: tuple[int, ...],
) -> dict[str, EnvsFigure]:  # fmt: skip
    """One actor's env steps/s with K simulators, overlap off and on (``"K/off"``, ``"K/on"``;
    K = 1 only off), ``steps`` env steps per simulator, through the replay; each with its own
    baseline, so that a shared machine's drift over the phase does not land in the ratio:
    overlap off where this process may use two cores, the bare simulator's steps/s on another
    core while the actor, held to one, steps ("beside"); else the mean of those measured just
    before and just after it ("around"); timed the same way, K bare simulators stepped in
    turn (:class:`BareBeside`, :func:`bare_rate`)."""
    cores = sorted(os.sched_getaffinity(0))
    out: dict[str, EnvsFigure] = {}
    for k in envs:
        for overlap in ("off", "on") if k > 1 else ("off",):
            args = [*config_args, "--set", f"actor.envs={k}", "--set", f"actor.overlap={overlap}"]
            if overlap == "off" and len(cores) >= 2:
                say(f"1 actor, {k} simulator(s), overlap off, on core {cores[0]}: {steps} steps "
                    f"each; the bare simulator meanwhile on core {cores[1]}")  # fmt: skip
                beside = BareBeside(config, cores[1], config.actor.step_nice, k)
                beside.start()
                try:
                    counters = actors_rates(args, root, port, 1, steps * k, cores[0])[0]
                finally:
                    bare, bare_k = beside.stop()
                how = "beside"
            else:
                say(f"1 actor, {k} simulator(s), overlap {overlap}: {steps} steps each")
                before = bare_rate(config, steps), bare_rate(config, steps, envs=k)
                counters = actors_rates(args, root, port, 1, steps * k)[0]
                bare = (before[0] + bare_rate(config, steps)) / 2
                bare_k, how = (before[1] + bare_rate(config, steps, envs=k)) / 2, "around"
            rate = counters["env_steps"] / counters["stepping_s"]
            out[f"{k}/{overlap}"] = EnvsFigure(rate, bare, bare_k, how)
    return out


def measure(
    config: Config, config_args: list[str], steps: int, updates: int, lag_seconds: float = 0.0,
    envs: tuple[int, ...] = (), weights_trials: int = WEIGHTS_TRIALS,
) -> E2EBench:  # fmt: skip
    root = tempfile.mkdtemp(prefix="tfd-bench-e2e-")
    port = harness.free_port()
    say(f"bare simulator loop, {steps} steps")
    bare = bare_rate(config, steps)
    replay_args = [
        *config_args, "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
        "--set", f"network.listen={harness.loopback(port)}", "--set", "network.mode=peer",
        "--set", "replay.samples_per_insert=-1", "--set", "replay.min_size_transitions=1000",
        "--set", f"actor.envs={max(envs, default=1)}",
    ]  # fmt: skip
    replay = subprocess.Popen(
        harness.tfd_argv("replay", *replay_args),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with harness.open_session(port) as s:
            keys = Keys(RUN)
            harness.wait_alive(s, keys.alive("replay"))
            rates, step_ms = _actor_figures(config_args, root, port, steps)
            by_envs = envs_figures(config, config_args, root, port, steps, envs) if envs else {}
            say("the policy forward alone, per robot, by batch size and precision")
            forward = policy_ms_per_sample(
                config.learner.variant, config.actor.compile != "off", device=config.actor.device
            )
            say("learner: batches from the replay vs resident tensors")
            fed_s, bare_s = learner_seconds(ReplayClient(s, keys, timeout_s=30), config, updates)
            say("weights: publish -> applied by every actor")
            weights = _weights_latency(s, keys, config, config_args, root, port, weights_trials)
    finally:
        harness.stop(replay)
    lag = e2e_lag.measure(config_args, lag_seconds) if lag_seconds > 0 else {}
    return E2EBench(
        bare, rates, {k: min(v) / bare for k, v in rates.items()}, step_ms,
        1.0 if step_ms["overlap"] else step_ms["env"] / (step_ms["env"] + step_ms["policy"]),
        updates / fed_s, updates / bare_s, bare_s / fed_s, weights.applied_ms, weights.first_ms,
        weights.arrived_ms, weights.sizes, forward,
        lag,
        {k: f.rate / f.bare for k, f in by_envs.items()},
        {k: f.rate * config.world.num_robots for k, f in by_envs.items()},
        {k: f.bare for k, f in by_envs.items()},
        {k: f.how for k, f in by_envs.items()},
        {k: f.bare_k for k, f in by_envs.items()},
        config.actor.device,
    )  # fmt: skip


def _actor_figures(
    config_args: list[str], root: str, port: int, steps: int
) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Each actor's steps/s with 1 and with 2 actors; where one actor alone spends a step (ms)."""
    every: dict[int, list[dict[str, float]]] = {}
    for n in (1, 2):
        say(f"{n} actor(s) through the replay, {steps} steps each")
        every[n] = actors_rates(config_args, root, port, n, steps)
    rates = {str(n): [c["env_steps"] / c["stepping_s"] for c in cs] for n, cs in every.items()}
    alone = every[1][0]
    per = 1e3 / alone["env_steps"]
    env_ms, policy_ms = alone["env_s"] * per, alone["policy_s"] * per
    overlapped = bool(alone.get("overlap", False))  # then the two do not add up
    step_ms = {
        "env": env_ms, "policy": policy_ms,
        "other": alone["stepping_s"] * per - env_ms - (0.0 if overlapped else policy_ms),
        "overlap": float(overlapped),
        "compiled": float(bool(alone.get("compiled", False))),  # its forward (actor.compile)
    }  # fmt: skip
    return rates, step_ms


def _weights_latency(
    s: zenoh.Session,
    keys: Keys,
    config: Config,
    config_args: list[str],
    root: str,
    port: int,
    trials: int,
) -> WeightsTimes:
    procs = [
        subprocess.Popen(
            harness.tfd_argv("actor", "--id", str(10 + k), *config_args, *_common(root, port)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for k in range(2)
    ]
    try:
        return weights_applied(s, keys, config, [10, 11], trials)
    finally:
        harness.stop(*procs)


def format_report(r: E2EBench) -> str:
    lines = [f"bare simulator loop: {r.bare_steps_per_s:.1f} env steps/s"]
    for n, rates in r.actor_steps_per_s.items():
        each = ", ".join(f"{x:.1f}" for x in rates)
        lines.append(
            f"{n} actor(s): {each} env steps/s; slowest / bare {r.actor_ratio[n]:.3f} "
            "(target >= 0.85)"
        )
    step = r.actor_step_ms
    if step.get("overlap"):
        lines.append(
            f"one actor, per env step: {step['env']:.2f} ms simulator and, meanwhile, "
            f"{step['policy']:.2f} ms policy forward{COMPILED[step['compiled']]} (overlap on); "
            f"{step['other']:.2f} ms the simulators waited"
        )
    else:
        lines.append(
            f"one actor, per env step: {step['env']:.2f} ms simulator, {step['policy']:.2f} ms "
            f"policy forward{COMPILED[step['compiled']]}, {step['other']:.2f} ms the rest; best "
            f"ratio a CPU forward allows {r.actor_ratio_bound:.3f}"
        )
    for name, by_batch in r.policy_ms_per_sample.items():
        each = ", ".join(f"batch {b}: {ms:.2f}" for b, ms in by_batch.items())
        lines.append(f"policy forward on {r.policy_device}, ms per robot, {name}: {each}")
    lines.append(
        f"learner: {r.learner_fed_updates_per_s:.2f} updates/s fed by the replay vs "
        f"{r.learner_resident_updates_per_s:.2f} on resident tensors: "
        f"ratio {r.learner_ratio:.3f} (target >= 0.9)"
    )
    lines.append(
        f"weights ({describe_sizes(r.weights_bytes)}) publish -> applied by both actors: "
        f"{weights_text(r.weights_ms, r.weights_arrived_ms)} (target <= 100; the first, as the "
        f"actors start: {r.weights_first_ms:.0f} ms)"
    )
    for key, ratio in r.envs_ratio.items():
        k, overlap = key.split("/")
        lines.append(
            f"1 actor, {k} simulator(s), overlap {overlap}: {r.envs_robot_steps_per_s[key]:.1f} "
            f"robot steps/s, {ratio:.3f} of the bare simulator {BASELINES[r.envs_baseline[key]]} "
            f"({r.envs_bare_steps_per_s[key]:.1f} steps/s; targets >= 0.80 on one core, batched, "
            ">= 0.95 with overlap on a second core)"
        )
        if int(k) > 1:
            bare_k = r.envs_bare_k_steps_per_s[key]
            of_k = ratio * r.envs_bare_steps_per_s[key] / bare_k
            lines.append(
                f"  {k} bare simulators stepped in turn, timed alike: {bare_k:.1f} steps/s each, "
                f"{bare_k / r.envs_bare_steps_per_s[key]:.3f} of one (what {k} cost in one "
                f"process); the actor is {of_k:.3f} of them"
            )
    lines += e2e_lag.format_lines(r.lag)
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=300, help="env steps per actor (300)")
    parser.add_argument("--updates", type=int, default=30, help="learner updates of each kind (30)")
    parser.add_argument(
        "--weights-trials", type=int, default=WEIGHTS_TRIALS, metavar="N",
        help="timed weights publications, after the first (reported apart) "
        f"(default {WEIGHTS_TRIALS})",
    )  # fmt: skip
    parser.add_argument(
        "--lag-seconds", type=float, default=60.0, metavar="S",
        help="wall time of each fresh-experience configuration (1 and 2 actors under the rate "
        "limiter); 0 skips that phase (default 60)",
    )  # fmt: skip
    parser.add_argument(
        "--envs", default="1,2,4,8", metavar="K,...",
        help="simulators per actor to measure one actor with, overlap off and on, each against "
        "the bare simulator and K bare simulators in turn (default 1,2,4,8; '' skips that phase)",
    )  # fmt: skip
    parser.add_argument(
        "--hosts", type=int, metavar="N",
        help="instead: the run across N hosts (Linux network namespaces; router and replay on "
        "one, actors on the others, TLS on) against the same run on one host (needs root)",
    )  # fmt: skip
    parser.add_argument(
        "--actors-per-host", type=int, default=2, metavar="K",
        help="with --hosts: actors on each actor host (default 2)",
    )  # fmt: skip
    parser.add_argument(
        "--split-cpus", action="store_true",
        help="with --hosts: the router's host and the learner's side on the first half of this "
        "process's CPUs, the actors on the rest, in both layouts (namespaces do not split CPUs; "
        "separate machines would not share them)",
    )  # fmt: skip
    parser.add_argument(
        "--engine", choices=["ray"],
        help="instead: the whole run (one actor) as Ray actors (tfd ray up, a one-node Ray "
        "cluster) against the same run under tfd up, one after the other, which goes first "
        "alternating by round (needs root and the ray extra; the smoke preset unless a "
        "configuration is given)",
    )  # fmt: skip
    parser.add_argument(
        "--window-s", type=float, default=30.0, metavar="S",
        help="with --engine: seconds of status read once the run trains (default 30)",
    )  # fmt: skip
    parser.add_argument(
        "--rounds", type=int, default=1, metavar="N",
        help="with --engine: rounds of both layouts, tfd up first in odd rounds and Ray in "
        "even ones (default 1; an even number cancels what the order does)",
    )  # fmt: skip
    harness.add_json_args(parser)
    add_config_args(parser)


def check_devices(config: Config) -> Config:
    """``config``, once its torch devices are known to be there: before anything starts, not
    in each actor's log after it.

    Raises:
        ConfigError: ``actor.device`` or ``learner.device`` names a CUDA device torch does not
            see.
    """
    torch_device(config.actor.device, "actor.device")
    torch_device(config.learner.device, "learner.device")
    return config


def run(args: argparse.Namespace) -> int:
    if args.weights_trials < 1:
        print(f"tfd bench e2e: --weights-trials {args.weights_trials}: at least 1", file=sys.stderr)
        return 2
    if args.hosts is not None:
        return run_hosts(args)
    if args.engine == "ray":
        from bench import e2e_ray

        if not config_given(args):
            args.preset = "smoke"
        return e2e_ray.run(args, resolve(args), config_flags(args))
    if args.split_cpus:
        print("tfd bench e2e: --split-cpus is only for --hosts", file=sys.stderr)
        return 2
    try:
        envs = tuple(int(k) for k in args.envs.split(",") if k.strip())
    except ValueError:
        envs = (0,)
    if any(not 1 <= k <= 64 for k in envs):
        print(f"tfd bench e2e: --envs {args.envs!r}: whole numbers 1-64", file=sys.stderr)
        return 2
    config = check_devices(resolve(args))
    result = measure(
        config, config_flags(args), args.steps, args.updates, args.lag_seconds, envs,
        args.weights_trials,
    )  # fmt: skip
    harness.print_result(result, args, format_report)
    return 0


def run_hosts(args: argparse.Namespace) -> int:
    from bench import e2e_hosts, netns

    if args.hosts < 2 or args.actors_per_host < 1:
        print("tfd bench e2e: --hosts needs N >= 2 and --actors-per-host >= 1", file=sys.stderr)
        return 2
    config = check_devices(resolve(args))
    try:
        split = e2e_hosts.CpuSplit.of(os.sched_getaffinity(0)) if args.split_cpus else None
    except e2e_hosts.CpuSplitError as exc:
        print(f"tfd bench e2e --hosts: {exc}", file=sys.stderr)
        return 2
    why = netns.unavailable()
    if why is not None:
        print(f"tfd bench e2e --hosts: {why}", file=sys.stderr)
        return 2
    result = e2e_hosts.measure(
        config, config_flags(args), args.hosts, args.actors_per_host,
        args.steps, args.updates, args.weights_trials, split,
    )  # fmt: skip
    harness.print_result(result, args, e2e_hosts.format_report)
    return 0
