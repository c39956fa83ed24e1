"""``tfd bench replay``: on frames rendered by the real simulator, each figure against a baseline
measured in the same run, an in-process store of stacked uint8 arrays (what a plain replay keeps):
the bytes held per stored transition (the store's own count and its RSS growth); inserted and
sampled transitions/s through a real ``tfd replay`` on loopback (batches of 32) against
in-process sampling of the stacked arrays; snapshot write and restore times; and the durability
figures of :mod:`bench.replay_durability` (the log's cost on inserts, its size and replay time,
latency during snapshots, restore memory). It also reports each codec's bytes per frame pair and
(de)compression time.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench import harness, replay_durability
from bench.harness import FramePair, compress_pairs
from bench.replay_durability import DurabilityBench, insert_parallel, parallel, served
from common.cliargs import add_config_args, resolve
from common.codec import CODECS, decompress
from common.config import Config
from common.transition import RobotStep
from services.replay import snapshot
from services.replay.storage import FrameStore

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


@dataclass
class ReplayBench:
    frames_rendered: int
    codec: str
    frame_pair_bytes: dict[str, float]  # mean compressed top + fpv, per codec
    compress_us: dict[str, float]
    decompress_us: dict[str, float]
    transitions: int
    bytes_per_transition: float  # the store's own count
    rss_bytes_per_transition: float
    baseline_bytes_per_transition: float
    memory_ratio: float  # baseline / ours
    insert_per_s: float
    sample_transitions_per_s: float
    baseline_sample_transitions_per_s: float
    sample_ratio: float  # ours through Zenoh / in-process baseline
    snapshot_transitions: int
    snapshot_s: float
    restore_s: float
    snapshot_bytes: int
    durability: DurabilityBench

    def as_dict(self) -> dict[str, Any]:
        rounded: dict[str, Any] = _rounded(asdict(self))
        return rounded


def _rounded(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return round(value, 3) if isinstance(value, float) else value


def _codec_figures(frames: list[FramePair]) -> tuple[dict[str, float], ...]:
    sizes: dict[str, float] = {}
    comp: dict[str, float] = {}
    decomp: dict[str, float] = {}
    for codec in CODECS:
        t0 = time.perf_counter()
        blobs = compress_pairs(frames, codec)
        t1 = time.perf_counter()
        for t, f in blobs:
            decompress(t, codec=codec)
            decompress(f, codec=codec)
        t2 = time.perf_counter()
        sizes[codec] = float(np.mean([len(t) + len(f) for t, f in blobs]))
        comp[codec] = (t1 - t0) / (2 * len(frames)) * 1e6
        decomp[codec] = (t2 - t1) / (2 * len(frames)) * 1e6
    return sizes, comp, decomp


def fill(store: FrameStore, blobs: list[tuple[bytes, bytes]], transitions: int) -> None:
    """Episodes of 200 steps from the pool; every stored blob is its own object, as on the wire."""
    step, k = 0, 0
    while store.inserted < transitions:
        if step == 0:
            top, fpv = blobs[k % len(blobs)]
            store.begin_episode(0, bytes(bytearray(top)), bytes(bytearray(fpv)))
            k += 1
        top, fpv = blobs[k % len(blobs)]
        k += 1
        step = (step + 1) % 200
        copied = bytes(bytearray(top)), bytes(bytearray(fpv))
        store.append(0, RobotStep(0, *copied, k % 3, 0.03, False, step == 0))


def store_bytes(store: FrameStore) -> int:
    """What the store holds: frame payloads, bytes-object and list overhead, the index arrays."""
    arrays = store.refs.nbytes + store.actions.nbytes + store.rewards.nbytes
    arrays += store.terminal.nbytes + store.ids.nbytes
    per_object = sys.getsizeof(b"") + 8  # header of a bytes object + its list slot
    return store.frame_bytes + 2 * store.frames_held * per_object + 8 * len(store._count) + arrays


ROUNDS = 4  # sampling: baseline and ours alternate this many times...
ROUND_S = 1.25  # ... for this long each, so drift on a shared machine hits both alike


class StackedBaseline:
    """A plain replay: stacked ``s`` and ``s'`` of both views as uint8, sampled in-process by
    fancy indexing (batches of 32)."""

    def __init__(self, frames: list[FramePair], capacity: int) -> None:
        px = frames[0][0].shape[0]
        shape = (capacity, 4, px, px)
        self.states = {k: np.empty(shape, np.uint8) for k in ("top", "fpv", "next_top", "next_fpv")}
        for i in range(capacity):
            t, f = frames[i % len(frames)]
            for k in ("top", "next_top"):
                self.states[k][i] = t
            for k in ("fpv", "next_fpv"):
                self.states[k][i] = f
        self.capacity = capacity
        self.bytes_per_transition = sum(a.nbytes for a in self.states.values()) // capacity
        self.rng = np.random.default_rng(0)

    def sample_for(self, seconds: float) -> int:
        """Sample for ``seconds``; returns the transitions sampled."""
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            idx = self.rng.integers(self.capacity, size=32)
            _ = [a[idx] for a in self.states.values()]
            count += 32
        return count


def zenoh_rates(
    config: Config, blobs: list[tuple[bytes, bytes]], transitions: int, base: StackedBaseline
) -> tuple[float, float, float]:
    """Insert (ACTORS clients in parallel, chunks of 32), then sample the way the learner does
    (``prefetch_depth`` queries in flight of ``batches_per_request`` x 32) through a real
    `tfd replay` process on loopback, in :data:`ROUNDS` rounds that alternate with the in-process
    ``base``; returns (inserted/s, sampled/s, the baseline's sampled/s)."""
    lc = config.learner
    with tempfile.TemporaryDirectory() as tmp, served(config, Path(tmp), transitions) as s:
        insert_rate = insert_parallel(s.client, blobs, transitions)
        rows = lc.batch_size * lc.batches_per_request

        def sample_for(limit: float) -> int:
            count = 0
            while time.perf_counter() < limit:
                count += len(s.client.sample(rows).ids)
            return count

        ours = theirs = 0.0
        for _ in range(ROUNDS):
            theirs += base.sample_for(ROUND_S) / ROUND_S
            limit = time.perf_counter() + ROUND_S
            ours += parallel([functools.partial(sample_for, limit)] * lc.prefetch_depth)
    return insert_rate, ours / ROUNDS, theirs / ROUNDS


def measure(config: Config, transitions: int, progress: bool = True) -> ReplayBench:
    def say(msg: str) -> None:
        if progress:
            print(f"bench replay: {msg}", file=sys.stderr, flush=True)

    codec = config.replay.codec
    say("rendering 4000 frame pairs with the simulator")
    frames = harness.render_frames(config, 4000)
    sizes, comp, decomp = _codec_figures(frames)
    blobs = compress_pairs(frames, codec)
    say(f"filling a store with {transitions} transitions ({codec})")
    before = rss_bytes()
    store = FrameStore(transitions)
    fill(store, blobs, transitions)
    rss = (rss_bytes() - before) / transitions
    ours = store_bytes(store) / transitions
    say("snapshot write and restore")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.snap"
        t0 = time.perf_counter()
        size = snapshot.write(path, store)
        t1 = time.perf_counter()
        del store
        snapshot.read(path, transitions)
        t2 = time.perf_counter()
    say("baseline: stacked uint8 arrays, 10000 transitions")
    base = StackedBaseline(frames, 10_000)
    base_bytes = base.bytes_per_transition
    say(f"inserting, then sampling through Zenoh on loopback, {ROUNDS} rounds against the baseline")
    insert_rate, sample_rate, base_rate = zenoh_rates(config, blobs, min(64_000, transitions), base)
    del base
    durability = replay_durability.measure(config, blobs, transitions, say)
    return ReplayBench(
        frames_rendered=len(frames), codec=codec, frame_pair_bytes=sizes, compress_us=comp,
        decompress_us=decomp, transitions=transitions, bytes_per_transition=ours,
        rss_bytes_per_transition=rss, baseline_bytes_per_transition=float(base_bytes),
        memory_ratio=base_bytes / ours, insert_per_s=insert_rate,
        sample_transitions_per_s=sample_rate, baseline_sample_transitions_per_s=base_rate,
        sample_ratio=sample_rate / base_rate, snapshot_transitions=transitions,
        snapshot_s=t1 - t0, restore_s=t2 - t1, snapshot_bytes=size, durability=durability,
    )  # fmt: skip


def format_report(r: ReplayBench) -> str:
    codecs = ", ".join(
        f"{c} {r.frame_pair_bytes[c]:.0f} B/pair "
        f"({r.compress_us[c]:.1f} us in, {r.decompress_us[c]:.1f} us out)"
        for c in r.frame_pair_bytes
    )
    return "\n".join([
        f"real frames, per top+fpv pair: {codecs}",
        f"memory: {r.bytes_per_transition:.0f} B/transition by the store's count, "
        f"{r.rss_bytes_per_transition:.0f} B by RSS growth, at {r.transitions} transitions "
        f"(target <= 1500); stacked baseline {r.baseline_bytes_per_transition:.0f} B: "
        f"{r.memory_ratio:.1f}x less",
        f"through Zenoh: {r.insert_per_s:.0f} inserted/s (target >= 20000), "
        f"{r.sample_transitions_per_s:.0f} sampled/s (target >= 30000); in-process stacked "
        f"baseline {r.baseline_sample_transitions_per_s:.0f} sampled/s: ratio {r.sample_ratio:.2f}",
        f"snapshot of {r.snapshot_transitions}: write {r.snapshot_s:.2f} s, restore "
        f"{r.restore_s:.2f} s, {r.snapshot_bytes / 1e6:.0f} MB (target <= 15 s each)",
        *replay_durability.format_report(r.durability),
    ])  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--transitions", type=int, default=400_000,
        help="store size for memory, snapshots and the log's replay (400000)",
    )  # fmt: skip
    harness.add_json_args(parser)
    add_config_args(parser)


def run(args: argparse.Namespace) -> int:
    result = measure(resolve(args), args.transitions)
    harness.print_result(result, args, format_report)
    return 0
