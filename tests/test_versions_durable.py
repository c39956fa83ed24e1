"""A learner SIGKILLed and started again never publishes a version number that already named
other weights, even when the rows of ``learner.jsonl`` after its start are lost: every
publication seen on the bus is kept by content (SHA-256 of its tensors), and no version number
maps to two networks."""

from __future__ import annotations

import hashlib
import signal
import subprocess
import threading
from pathlib import Path

import zenoh

from bench.harness import free_port
from common.bus import ReplayClient, session_config
from common.config import NetworkConfig
from common.run_record import RunPaths
from common.wire import Keys, Weights, decode
from services.learner.versions import read_ceiling
from tests.test_learner_service import learner_args, stop_all, wait_for
from tests.test_replay_service import RUN, Service, chunk, wait_alive

KEYS = Keys(RUN)
EVERY_UPDATE = ["--set", "learner.publish_every_updates=1"]
NO_TIMED_CHECKPOINT = ["--set", "learner.checkpoint_interval_s=100000"]


class Published:
    """Every weights publication seen: version -> the digests of the networks it named."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.digests: dict[int, set[tuple[int, str]]] = {}

    def on_weights(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), Weights)
        digest = hashlib.sha256(msg.tensors).hexdigest()
        with self.lock:
            self.digests.setdefault(msg.version, set()).add((msg.incarnation, digest))

    def top(self) -> int:
        with self.lock:
            return max(self.digests, default=-1)

    def incarnations(self) -> set[int]:
        with self.lock:
            return {i for seen in self.digests.values() for i, _ in seen}

    def reused(self) -> dict[int, int]:
        """Versions that named more than one network: version -> how many."""
        with self.lock:
            return {
                v: len({d for _, d in seen}) for v, seen in self.digests.items()
                if len({d for _, d in seen}) > 1
            }  # fmt: skip


def test_a_killed_learner_never_reuses_a_version_even_with_its_rows_lost(tmp_path: Path) -> None:
    port, paths = free_port(), RunPaths(tmp_path / RUN)
    replay = Service(tmp_path, port)
    replay.start("--set", "replay.min_size_transitions=100")
    logs = tmp_path / "learner.log"
    learner = [*learner_args(port, tmp_path), *EVERY_UPDATE, *NO_TIMED_CHECKPOINT]
    procs: list[subprocess.Popen[bytes]] = []
    seen = Published()
    conf = session_config(NetworkConfig(mode="peer", connect=f"tcp/127.0.0.1:{port}"))
    try:
        with zenoh.open(conf) as s:
            wait_alive(s)
            client = ReplayClient(s, KEYS, timeout_s=10)
            for actor in range(12):  # 192 transitions: samples flow from the start
                assert client.insert(chunk(actor, 0, 0, 16, base=10 * actor)).stored == 16
            sub = s.declare_subscriber(KEYS.weights, seen.on_weights)
            with open(logs, "ab") as log:
                procs.append(subprocess.Popen(learner, stdout=log, stderr=log))
            # past what the record's estimate allows for: ceil(100 / 1) + 1 versions
            wait_for(lambda: seen.top() >= 110, 240, "the learner never reached v110")
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait(timeout=10)
            first_life = seen.incarnations()
            before = seen.top()
            rows = paths.learner.read_text().splitlines()
            paths.learner.write_text(rows[0] + "\n")  # the rows after its start line are lost
            with open(logs, "ab") as log:
                procs.append(subprocess.Popen(learner, stdout=log, stderr=log))
            wait_for(
                lambda: len(seen.incarnations() - first_life) == 1 and seen.top() > before,
                240,
                "the restarted learner published nothing above the killed one's versions",
            )
            del sub
    finally:
        stop_all(procs, replay, logs)
    assert seen.reused() == {}, f"versions naming two networks: {seen.reused()}"
    ceiling = read_ceiling(paths.weights_version)
    assert ceiling is not None and ceiling >= seen.top()
