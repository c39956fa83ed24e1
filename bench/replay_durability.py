"""The replay's durability figures for ``tfd bench replay``, each against a baseline of the same
run: inserted transitions/s through a real ``tfd replay`` with its log on against off (target
>= 0.9) and the log's bytes per transition; the time a start takes to replay a log of N
transitions (target <= 15 s for 400,000); the longest insert and sample latency while snapshots
of a full store are being written, against the same without snapshots (target <= 100 ms), with
the longest lock hold the replay logged; and the peak memory of a restore over the snapshot's
size, as the peak RSS growth of a fresh process reading it (target <= 1.5x).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from bench import harness
from bench.harness import CHUNK_STEPS
from common.bus import ReplayClient
from common.config import Config, RunConfig
from common.run_record import RunPaths
from common.wire import Keys, encode
from services.replay.durability import Durability
from services.replay.log import SegmentWriter

ACTORS = 2
RUN = "bench"
NO_SNAPSHOTS = ("--set", "replay.snapshot_interval_s=3600")
LOG_OFF = ("--set", "replay.log_enabled=false")
SNAPSHOT_LINE = re.compile(r"snapshot of .* in ([\d.]+) s \(the lock held ([\d.]+) ms\)")
_PEAK = """
import sys, time
from pathlib import Path
def status(key):
    return [int(l.split()[1]) * 1024 for l in open("/proc/self/status") if l.startswith(key)][0]
from services.replay import snapshot
try:
    open("/proc/self/clear_refs", "w").write("5")  # the peak so far: forgotten
except OSError:
    pass
before = status("VmRSS:")
start = time.perf_counter()
snapshot.read(Path(sys.argv[1]))
print(status("VmHWM:") - before, time.perf_counter() - start)
"""


@dataclass
class DurabilityBench:
    insert_transitions: int
    log_insert_per_s: float
    nolog_insert_per_s: float
    log_insert_ratio: float  # log on / off (target >= 0.9)
    log_cpu_us: float  # the replay's CPU per inserted transition, log on
    nolog_cpu_us: float
    log_bytes_per_transition: float
    log_replay_transitions: int
    log_replay_s: float  # a start replaying a log of that many (target <= 15 s for 400k)
    stall_transitions: int  # the store snapshotted while inserts and samples go on
    snapshots_in_window: int
    snapshot_write_s: float  # the longest, as the replay logged it
    lock_held_ms: float  # the longest, as the replay logged it
    insert_max_ms: float  # while snapshots are written (target <= 100)
    sample_max_ms: float
    baseline_insert_max_ms: float  # the same store, no snapshot
    baseline_sample_max_ms: float
    service_start_s: float  # SIGTERM'd full store: start to alive, restore included
    snapshot_bytes: int
    restore_peak_bytes: int
    restore_peak_ratio: float  # peak RSS growth / file size (target <= 1.5)
    restore_s: float


@dataclass
class Served:
    client: ReplayClient
    run_dir: Path
    proc: subprocess.Popen[bytes]


@contextlib.contextmanager
def served(config: Config, root: Path, capacity: int, *flags: str) -> Iterator[Served]:
    """A ``tfd replay`` of run ``bench`` under ``root`` on a free port, ready (alive); stopped
    with SIGTERM at the end (it writes its snapshot). Its log goes to ``root/replay.log``."""
    port = harness.free_port()
    args = harness.tfd_argv(
        "replay", "--set", f"run.name={RUN}", "--set", f"run.root_dir={root}",
        "--set", f"network.listen={harness.loopback(port)}", "--set", "network.mode=peer",
        "--set", f"replay.capacity_transitions={capacity}",
        "--set", f"replay.min_size_transitions={min(1000, capacity)}",
        "--set", "replay.samples_per_insert=-1", "--set", f"replay.codec={config.replay.codec}",
        *flags,
    )  # fmt: skip
    with open(root / "replay.log", "ab") as log:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=log)
    try:
        with harness.open_session(port) as session:
            harness.wait_alive(session, Keys(RUN).alive("replay"))
            yield Served(ReplayClient(session, Keys(RUN), timeout_s=60), root / RUN, proc)
    finally:
        harness.stop(proc, timeout_s=300)


def parallel(work: list[Callable[[], int]]) -> float:
    """Run each callable on its own thread; returns items done per second in all."""
    done = [0] * len(work)

    def run_one(k: int) -> None:
        done[k] = work[k]()

    threads = [threading.Thread(target=run_one, args=(k,)) for k in range(len(work))]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / (time.perf_counter() - start)


def insert_parallel(
    client: ReplayClient, blobs: list[tuple[bytes, bytes]], transitions: int, first_actor: int = 0
) -> float:
    """Insert ``transitions`` from ACTORS clients in parallel (chunks of 32); returns the rate."""
    per_actor = transitions // CHUNK_STEPS // ACTORS

    def insert_all(actor: int) -> Callable[[], int]:
        chunks = harness.chunks(blobs, per_actor, actor)
        return lambda: sum(client.insert(c).stored for c in chunks)

    return parallel([insert_all(first_actor + a) for a in range(ACTORS)])


def log_bytes(run_dir: Path) -> int:
    return sum(p.stat().st_size for p in RunPaths(run_dir).replay_log.glob("*.seg"))


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class InsertFigures:
    per_s: float  # best of the rounds
    cpu_us: float  # the replay's CPU per inserted transition, least of the rounds


def insert_rates(
    config: Config, blobs: list[tuple[bytes, bytes]], transitions: int, rounds: int = 3
) -> tuple[InsertFigures, InsertFigures, float]:
    """Inserts through a fresh replay with the log on, then off, ``rounds`` times: the best
    rate and least CPU of each (a shared machine only ever slows a round down), and the log's
    bytes per transition."""
    best = {True: InsertFigures(0.0, float("inf")), False: InsertFigures(0.0, float("inf"))}
    per_transition = 0.0
    for _ in range(rounds):
        for logged in (True, False):
            with (
                tempfile.TemporaryDirectory() as tmp,
                served(config, Path(tmp), transitions, *(() if logged else LOG_OFF)) as s,
            ):
                cpu = cpu_s(s.proc.pid)
                rate = insert_parallel(s.client, blobs, transitions)
                cpu_us = 1e6 * (cpu_s(s.proc.pid) - cpu) / transitions
                if logged:
                    per_transition = log_bytes(s.run_dir) / transitions
            was = best[logged]
            best[logged] = InsertFigures(max(was.per_s, rate), min(was.cpu_us, cpu_us))
    return best[True], best[False], per_transition


def log_replay_s(config: Config, blobs: list[tuple[bytes, bytes]], transitions: int) -> float:
    """Seconds a start takes to replay a log of ``transitions`` into an empty store."""
    with tempfile.TemporaryDirectory() as tmp:
        replay = dataclasses.replace(
            config.replay,
            capacity_transitions=transitions,
            min_size_transitions=min(config.replay.min_size_transitions, transitions),
        )
        cfg = dataclasses.replace(config, run=RunConfig(name=RUN, root_dir=tmp), replay=replay)
        paths = RunPaths.of(cfg.run)
        writer = SegmentWriter(paths.replay_log, 0)
        for actor in range(ACTORS):
            for c in harness.chunks(blobs, transitions // CHUNK_STEPS // ACTORS, actor):
                writer.append(encode(c))
        writer.close()
        start = time.perf_counter()
        store = Durability(cfg, paths).restore().store
        seconds = time.perf_counter() - start
        assert store.inserted == transitions // CHUNK_STEPS // ACTORS * CHUNK_STEPS * ACTORS
    return seconds


def latencies(
    served: Served, blobs: list[tuple[bytes, bytes]], seconds: float, actor: int, snapshots: int
) -> tuple[float, float, int]:
    """Longest insert and sample call (ms) of one client each, calling one after another for
    ``seconds``, and longer (up to 5 minutes) until ``snapshots`` snapshots have been put in
    place; returns them and how many were."""
    client, stop = served.client, threading.Event()
    worst = [0.0, 0.0]

    def timed(k: int, call: Callable[[int], object]) -> Callable[[], None]:
        def loop() -> None:
            n = 0
            while not stop.is_set():
                start = time.perf_counter()
                call(n)
                worst[k] = max(worst[k], time.perf_counter() - start)
                n += 1

        return loop

    chunks = harness.chunks(blobs, 10_000, actor)
    threads = [
        threading.Thread(target=timed(0, lambda n: client.insert(chunks[n % len(chunks)]))),
        threading.Thread(target=timed(1, lambda n: client.sample(32))),
    ]
    path = RunPaths(served.run_dir).replay_snapshot
    inode, placed = _inode(path), 0
    for t in threads:
        t.start()
    start = time.monotonic()

    def more() -> bool:
        elapsed = time.monotonic() - start
        return elapsed < seconds or (placed < snapshots and elapsed < 300)

    while more():
        if (now := _inode(path)) != inode:
            inode, placed = now, placed + 1
        time.sleep(0.002)
    stop.set()
    for t in threads:
        t.join()
    return 1000 * worst[0], 1000 * worst[1], placed


def _inode(path: Path) -> int:
    try:
        return path.stat().st_ino
    except FileNotFoundError:
        return -1


def restore_peak(path: Path) -> tuple[int, float]:
    """Peak RSS growth (bytes) of a fresh process reading the snapshot ``path``, and seconds."""
    out = subprocess.run(
        [sys.executable, "-c", _PEAK, str(path)], capture_output=True, text=True, check=True
    ).stdout.split()
    return int(out[0]), float(out[1])


def snapshot_figures(root: Path) -> tuple[float, float]:
    """The longest snapshot write (s) and lock hold (ms) the replay logged."""
    found = SNAPSHOT_LINE.findall((root / "replay.log").read_text(errors="replace"))
    return max((float(s) for s, _ in found), default=0.0), max(
        (float(ms) for _, ms in found), default=0.0
    )


def measure(
    config: Config, blobs: list[tuple[bytes, bytes]], transitions: int, say: Callable[[str], None]
) -> DurabilityBench:
    inserted = min(transitions, 64_000)
    say(f"inserts/s with the log on and off, {inserted} transitions each, 3 times")
    on, off, per_transition = insert_rates(config, blobs, inserted)
    say(f"replaying a log of {transitions} transitions")
    replay_s = log_replay_s(config, blobs, transitions)
    say(f"latency while snapshots of {transitions} transitions are written")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        snap = RunPaths(root / RUN).replay_snapshot
        with served(config, root, transitions, *NO_SNAPSHOTS) as s:
            insert_parallel(s.client, blobs, transitions)
            base_insert, base_sample, _ = latencies(s, blobs, 5.0, 7, snapshots=0)
        peak, restore_s = restore_peak(snap)
        size = snap.stat().st_size
        start = time.monotonic()
        with served(config, root, transitions, "--set", "replay.snapshot_interval_s=0.5") as s:
            started = time.monotonic() - start
            insert_ms, sample_ms, snapshots = latencies(s, blobs, 5.0, 8, snapshots=2)
        write_s, held_ms = snapshot_figures(root)
    return DurabilityBench(
        insert_transitions=inserted, log_insert_per_s=on.per_s, nolog_insert_per_s=off.per_s,
        log_insert_ratio=on.per_s / off.per_s, log_cpu_us=on.cpu_us, nolog_cpu_us=off.cpu_us,
        log_bytes_per_transition=per_transition,
        log_replay_transitions=transitions, log_replay_s=replay_s, stall_transitions=transitions,
        snapshots_in_window=snapshots, snapshot_write_s=write_s, lock_held_ms=held_ms,
        insert_max_ms=insert_ms, sample_max_ms=sample_ms, baseline_insert_max_ms=base_insert,
        baseline_sample_max_ms=base_sample, service_start_s=started, snapshot_bytes=size,
        restore_peak_bytes=peak, restore_peak_ratio=peak / size, restore_s=restore_s,
    )  # fmt: skip


def format_report(r: DurabilityBench) -> list[str]:
    return [
        f"log: {r.log_insert_per_s:.0f} inserted/s with it, {r.nolog_insert_per_s:.0f} without "
        f"({r.insert_transitions} each, best of 3): ratio {r.log_insert_ratio:.2f} (target "
        f">= 0.9); the replay's CPU {r.log_cpu_us:.1f} us/transition with it, "
        f"{r.nolog_cpu_us:.1f} without; {r.log_bytes_per_transition:.0f} log bytes/transition",
        f"start: a log of {r.log_replay_transitions} transitions replayed in "
        f"{r.log_replay_s:.2f} s (target <= 15 s for 400000)",
        f"while {r.snapshots_in_window} snapshots of {r.stall_transitions} were written (longest "
        f"{r.snapshot_write_s:.2f} s, the lock held at most {r.lock_held_ms:.1f} ms): longest "
        f"insert {r.insert_max_ms:.0f} ms, sample {r.sample_max_ms:.0f} ms (target <= 100); "
        f"without snapshots {r.baseline_insert_max_ms:.0f} ms, {r.baseline_sample_max_ms:.0f} ms",
        f"restore of {r.snapshot_bytes / 1e6:.0f} MB: {r.restore_s:.2f} s, peak memory "
        f"{r.restore_peak_ratio:.2f}x the file (target <= 1.5); the service was up again in "
        f"{r.service_start_s:.1f} s",
    ]
