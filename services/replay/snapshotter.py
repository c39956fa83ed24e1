"""When the replay snapshots, on which thread, and how a stop ends: the last snapshot.

A snapshot (:mod:`services.replay.durability`) starts every ``replay.snapshot_interval_s``
(counted from when the replay begins serving and from the last one started) and as soon as
``replay.snapshot_log_bytes`` of log have piled up, on a thread of its own, one at a time: the
replay's lock is held only to start a new log segment and copy the state, so inserts and samples
go on while the file is written. A snapshot that fails keeps the replay serving (the log keeps
what it held); one a full disk refused says so in the disk state, and while the disk is full a
snapshot, a copy of the whole state, is tried at most every :data:`DISK_SNAPSHOT_RETRY_S`. With
``replay.fsync = "interval"`` the same tick fsyncs the log when due.

At the stop, once the workers are done, :meth:`Snapshotter.finish` waits for a snapshot under
way and writes the last one; if it cannot, the log is fsynced and closed, so what was
acknowledged is still kept.
"""

from __future__ import annotations

import logging
import threading
import time

from common.config import ReplayConfig
from common.diskspace import is_disk_full
from services.replay.durability import Durability
from services.replay.table import ReplayTable

log = logging.getLogger("tfd.replay")
DISK_SNAPSHOT_RETRY_S = 5.0  # a snapshot a full disk refused is tried again after this


class Snapshotter:
    """The snapshot thread of one replay (the module doc)."""

    def __init__(self, config: ReplayConfig, table: ReplayTable, durability: Durability) -> None:
        self.config = config
        self.table = table
        self.durability = durability
        self._lock = threading.Lock()  # one snapshot at a time
        self._thread: threading.Thread | None = None
        self._last = time.monotonic()  # when the last snapshot started

    def serving(self, now: float) -> None:
        """The replay begins serving at ``now``: the interval counts from here."""
        self._last = now

    def write(self) -> float:
        """Copy the state under the lock (the log moves on to a new segment there), write it
        outside the lock, then delete the log segments it holds; returns the seconds it took.

        Raises:
            OSError: the snapshot or the new segment cannot be written (the log is kept).
        """
        t = self.table
        start = time.monotonic()
        with self._lock:
            into = t.store.state_buffers()  # fresh memory touched outside the lock
            with t.lock:
                locked = time.monotonic()
                frozen = self.durability.freeze(t.store, t.sampler, t.counters.sampled, into)
                held = time.monotonic() - locked
            size = self.durability.write(frozen)
        seconds = time.monotonic() - start
        log.info(
            "snapshot of %d transitions, %.0f MB, in %.2f s (the lock held %.1f ms)",
            frozen.state.size, size / 1e6, seconds, 1000 * held,
        )  # fmt: skip
        return seconds

    def _job(self) -> None:
        t = self.table
        try:
            self.write()
        except OSError as exc:  # e.g. a full disk: keep serving, try again later
            if is_disk_full(exc):
                t.disk.say_failed(log, time.monotonic(), "snapshot", t.run_dir)
            else:
                log.error("snapshot failed: %s", exc)
        else:
            t.disk.say_written(log, time.monotonic(), "snapshot")

    def tick(self, now: float) -> None:
        """From the serve loop: start a snapshot when one is due; fsync the log when due."""
        cfg = self.config
        piled = 0 < cfg.snapshot_log_bytes <= self.durability.log_bytes
        due = now - self._last >= cfg.snapshot_interval_s or piled
        if self.table.disk.full and now - self._last < DISK_SNAPSHOT_RETRY_S:
            due = False  # a full disk: a copy of the whole state at most this often
        if due and (self._thread is None or not self._thread.is_alive()):
            self._thread = threading.Thread(target=self._job, daemon=True)
            self._thread.start()
            self._last = now
        try:
            self.durability.sync_if_due(now)
        except OSError as exc:
            log.error("log fsync failed: %s", exc)

    def finish(self) -> None:
        """At stop, once the workers are done: the last snapshot, or at least a synced log;
        the log is closed."""
        if self._thread is not None:
            self._thread.join()
        try:
            seconds = self.write()
        except OSError as exc:
            log.error("stopped without a snapshot (%s); the log keeps what was stored", exc)
            self.durability.close(sync=True)
        else:
            log.info(
                "stopped: snapshot of %d transitions in %.2f s", self.table.store.size, seconds
            )
            self.durability.close(sync=False)
