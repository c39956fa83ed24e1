"""The fresh-experience phase of ``tfd bench e2e``: how fresh is the experience that reaches the
replay while its rate limiter holds the actors back, and how old is what the learner trains on?

A real ``tfd replay`` with the rate limiter on (``replay.samples_per_insert`` as configured, by
default one update per env step; ``min_size_transitions`` small, so learning starts within
seconds), a real ``tfd learner`` and 1, then 2 ``tfd actor`` processes: each configuration from
scratch (its own run folder and port) for a fixed wall time once its actors are alive. Reported
per configuration, from the services' status at the end: the lag of the arriving experience
(the replay's: the learner's version minus each chunk's acting version, and seconds since that
version), the age of the trained rows (the learner's: its latest logging window; also the worst
window's p95 from ``learner.jsonl``; uniform sampling from a large replay makes it long by
design), each actor's resends, duplicates, dropped chunks, time throttled and waited, and
steps/s, and the replay's duplicates. Targets: arriving p95 lag <= 3 versions and <= 10 s; no
resends, no duplicates.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import zenoh

from bench import harness
from common.run_record import RunPaths
from common.wire import ActorStatus, Keys, LearnerStatus, ReplayStatus

RUN = "bench-e2e-lag"
MIN_SIZE = 200  # transitions before sampling starts: seconds of stepping
MAX_LAG_VERSIONS = 3.0  # p95 targets
MAX_LAG_S = 10.0
ACTOR_FIELDS = ("env_steps", "steps_per_s", "resends", "duplicates", "dropped", "throttled_s",
                "waited_s")  # fmt: skip


@dataclass(frozen=True)
class LagRun:
    """One configuration's figures at the end of its wall time (NaN: not measured)."""

    seconds: float  # how long the actors ran
    updates: int
    weights_version: int
    lag_versions_mean: float
    lag_versions_p95: float
    lag_s_mean: float
    lag_s_p95: float
    worst_lag_versions_p95: float  # the worst logging window of the run (learner.jsonl)
    worst_lag_s_p95: float
    # freshness at the replay: the learner's version minus the acting version of each arriving
    # chunk (what flow control bounds; the learner's figures above are the age of trained rows,
    # which uniform sampling from a large replay makes long by design)
    insert_lag_versions_mean: float
    insert_lag_versions_p95: float
    insert_lag_s_mean: float
    insert_lag_s_p95: float
    replay_duplicates: int
    replay_insert_blocked_s: float
    actors: dict[str, dict[str, float]]  # actor id -> ACTOR_FIELDS

    def meets(self) -> bool:
        """p95 lag of the arriving experience within the targets, no resends and no duplicates
        anywhere."""
        quiet = all(a["resends"] == 0 and a["duplicates"] == 0 for a in self.actors.values())
        lag_ok = (
            self.insert_lag_versions_p95 <= MAX_LAG_VERSIONS and self.insert_lag_s_p95 <= MAX_LAG_S
        )
        return lag_ok and quiet and self.replay_duplicates == 0

    def as_dict(self) -> dict[str, Any]:
        """The figures as JSON takes them: null where not measured."""
        figures = {k: None if _nan(v) else v for k, v in asdict(self).items()}
        return {**figures, "meets_target": self.meets()}


def _nan(value: Any) -> bool:
    return isinstance(value, float) and math.isnan(value)


def say(msg: str) -> None:
    print(f"bench e2e: {msg}", file=sys.stderr, flush=True)


class Stack:
    """A replay, a learner and actors of one configuration as ``tfd`` processes, each logging to
    its own file in a fresh run folder."""

    def __init__(self, config_args: list[str]) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="tfd-bench-lag-"))
        self.port = harness.free_port()
        self.config_args = [
            *config_args, "--set", f"run.name={RUN}", "--set", f"run.root_dir={self.root}",
            "--set", f"replay.min_size_transitions={MIN_SIZE}",
        ]  # fmt: skip
        self.procs: dict[str, subprocess.Popen[bytes]] = {}  # in the order started

    def start(self, name: str, *args: str, listen: bool = False) -> None:
        """``tfd ARGS...`` logging to ``<name>.log``; it listens on the port, or connects to it."""
        endpoint = harness.loopback(self.port)
        net = (
            ["network.mode=peer", f"network.listen={endpoint}"]
            if listen
            else [f"network.connect={endpoint}"]
        )
        flags = [arg for setting in net for arg in ("--set", setting)]
        argv = harness.tfd_argv(*args, *self.config_args, *flags)
        with open(self.root / f"{name}.log", "wb") as log:
            self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)

    def check(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode}")

    def stop(self) -> None:
        """Actors first, then the learner, then the replay: each with its clean SIGTERM stop."""
        for proc in reversed(self.procs.values()):
            if proc.poll() is None:
                try:
                    harness.stop(proc)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()

    def tail(self, lines: int = 15) -> str:
        out = []
        for path in sorted(self.root.glob("*.log")):
            out += [f"--- {path}", *path.read_text(errors="replace").splitlines()[-lines:]]
        return "\n".join(out)


def lag_run(config_args: list[str], actors: int, seconds: float) -> LagRun:
    """One configuration: replay, learner and ``actors`` actors for ``seconds`` once all alive."""
    stack = Stack(config_args)
    keys = Keys(RUN)
    try:
        stack.start("replay", "replay", listen=True)
        with harness.open_session(stack.port) as s:
            harness.wait_alive(s, keys.alive("replay"))
            stack.start("learner", "learner")
            harness.wait_alive(s, keys.alive("learner"))
            for k in range(actors):
                stack.start(f"actor-{k}", "actor", "--id", str(k))
            for k in range(actors):
                harness.wait_alive(s, keys.alive("actor", k))
            say(f"fresh experience: {actors} actor(s) under the rate limiter for {seconds:g} s")
            start = time.monotonic()
            while time.monotonic() - start < seconds:
                stack.check()
                time.sleep(min(1.0, max(seconds - (time.monotonic() - start), 0.0)))
            result = _figures(s, keys, actors, time.monotonic() - start, stack.root)
    except (TimeoutError, RuntimeError) as exc:
        raise RuntimeError(f"{exc}\n{stack.tail()}") from exc
    finally:
        stack.stop()
    return result


def _figures(s: zenoh.Session, keys: Keys, actors: int, seconds: float, root: Path) -> LagRun:
    """Every service's figures now; ``RuntimeError`` when one does not answer."""
    learner = harness.query_status(s, keys.status("learner"), LearnerStatus)
    replay = harness.query_status(s, keys.status("replay"), ReplayStatus, timeout_s=10)
    each = {k: harness.query_status(s, keys.status("actor", k), ActorStatus) for k in range(actors)}
    if learner is None or replay is None or any(a is None for a in each.values()):
        raise RuntimeError("a service did not answer its status query")
    worst_v, worst_s = worst_windows(RunPaths(root / RUN).learner)
    return LagRun(
        seconds, learner.updates, learner.weights_version,
        learner.lag_versions_mean, learner.lag_versions_p95, learner.lag_s_mean,
        learner.lag_s_p95, worst_v, worst_s, replay.insert_lag_versions_mean,
        replay.insert_lag_versions_p95, replay.insert_lag_s_mean, replay.insert_lag_s_p95,
        replay.duplicates, replay.insert_blocked_s,
        {str(k): {f: float(getattr(a, f)) for f in ACTOR_FIELDS} for k, a in each.items()},
    )  # fmt: skip


def worst_windows(learner_file: Path) -> tuple[float, float]:
    """The largest p95 lag in versions and in seconds over the windows of ``learner.jsonl``
    (NaN where none measured it)."""
    worst = {"lag_versions_p95": math.nan, "lag_s_p95": math.nan}
    lines = learner_file.read_text().splitlines() if learner_file.exists() else []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            continue
        for key, value in worst.items():
            if isinstance(row.get(key), int | float):
                worst[key] = row[key] if math.isnan(value) else max(value, row[key])
    return worst["lag_versions_p95"], worst["lag_s_p95"]


def measure(
    config_args: list[str], seconds: float, counts: tuple[int, ...] = (1, 2)
) -> dict[str, LagRun]:
    """Each configuration of ``counts`` actors, one after the other."""
    return {str(n): lag_run(config_args, n, seconds) for n in counts}


def _num(x: float, digits: int = 1) -> str:
    return "n/a" if math.isnan(x) else f"{x:.{digits}f}"


def format_lines(runs: dict[str, LagRun]) -> list[str]:
    lines = []
    for n, r in runs.items():
        lines.append(
            f"fresh experience, {n} actor(s), {r.seconds:.0f} s under the rate limiter: "
            f"{r.updates} updates, weights v{r.weights_version}; arriving experience lag p95 "
            f"{_num(r.insert_lag_versions_p95)} versions and {_num(r.insert_lag_s_p95)} s (mean "
            f"{_num(r.insert_lag_versions_mean)}, {_num(r.insert_lag_s_mean)} s); trained rows' "
            f"age p95 {_num(r.lag_versions_p95)} versions and {_num(r.lag_s_p95)} s (worst "
            f"window {_num(r.worst_lag_versions_p95)}, {_num(r.worst_lag_s_p95)} s); replay "
            f"duplicates {r.replay_duplicates}, inserts blocked {r.replay_insert_blocked_s:.0f} s"
        )
        for k, a in r.actors.items():
            lines.append(
                f"  actor {k}: {a['steps_per_s']:.1f} env steps/s, {a['resends']:.0f} resends, "
                f"{a['duplicates']:.0f} duplicates, {a['dropped']:.0f} dropped, throttled "
                f"{a['throttled_s']:.1f} s, waited {a['waited_s']:.1f} s"
            )
        lines.append(
            f"  target: arriving p95 lag <= {MAX_LAG_VERSIONS:g} versions and <= {MAX_LAG_S:g} "
            f"s, zero resends and duplicates: {'met' if r.meets() else 'missed'}"
        )
    return lines
