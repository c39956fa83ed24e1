"""What makes the replay's acknowledgements promises: its snapshot and its log, together.

- **Start** (:meth:`Durability.restore`): the newest snapshot is read, then the log segments
  written after it (the snapshot's ``extra.log_next`` is the first segment it does not hold) are
  replayed in order through :func:`store_chunk`, the insert path of live inserts, so the
  duplicate filter (part of the store's state) and FIFO eviction come out as they were. A torn
  last record is dropped (it was never acknowledged). Segments the snapshot holds, left by a
  compaction cut short, are deleted, and the log goes on in a new segment after every other.
- **Inserts**: the insert path (:mod:`services.replay.inserts`) calls :meth:`append` with a
  chunk's wire bytes under the replay's lock, before storing the chunk, and :meth:`commit`
  before acknowledging it (an fsync with ``replay.fsync = "always"``; the snapshotter,
  :mod:`services.replay.snapshotter`, calls :meth:`sync_if_due` for ``"interval"``).
- **Snapshots**: :meth:`freeze`, under the replay's lock, moves the log on to a new segment and
  copies the state (the index arrays; shallow lists of the immutable blobs); :meth:`write`,
  outside the lock, writes the file (fsync, rename, folder fsync) and then deletes the segments
  it holds.

Damage (:class:`~services.replay.snapshot.SnapshotError`, :class:`~services.replay.log.LogError`)
stops the start, unless ``start_empty``: then the snapshot and the log are moved into
``replay-damaged/<time>-<pid>/`` (kept, out of the way) and the replay starts empty. For a log
segment damaged in the middle there is a lesser remedy, asked for explicitly with
``replay.log_recovery = "keep-before-damage"`` (as Redis's ``aof-load-truncated``): the snapshot
and every record before the damage are restored, the damaged segment and the later ones are
moved aside, and the loss is said in an ERROR line.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.run_record import RunPaths
from common.wire import Chunk, WireError, decode
from services.replay import snapshot
from services.replay.log import (
    SUFFIX,
    LogError,
    LogReader,
    SegmentWriter,
    delete_segments,
    segment_numbers,
    segment_path,
)
from services.replay.sampler import Sampler, SamplerState, make_sampler
from services.replay.storage import FrameStore, StoreState

log = logging.getLogger("tfd.replay")


def store_chunk(store: FrameStore, sampler: Sampler, chunk: Chunk) -> list[int] | None:
    """The one insert path, live and at restore: the chunk's transitions into the store and their
    positions into the sampler; ``None`` for a duplicate."""
    ids = store.insert_chunk(chunk)
    for tid in ids or []:
        sampler.insert(tid % store.capacity)
    return ids


@dataclass(frozen=True)
class Restored:
    """What a start comes back with."""

    store: FrameStore
    sampler: Sampler
    sampled: int  # the rate limiter's count, from the snapshot


@dataclass(frozen=True)
class Frozen:
    """A snapshot's content, copied under the replay's lock, written outside it."""

    state: StoreState
    sampler: SamplerState
    sampled: int
    log_next: int  # the first log segment the snapshot does not hold


class Durability:
    """The snapshot at ``paths.replay_snapshot`` and the log in ``paths.replay_log``."""

    def __init__(self, config: Config, paths: RunPaths) -> None:
        self.config = config
        self.paths = paths
        self.log: SegmentWriter | None = None  # None with replay.log_enabled off
        self._log_next = 0  # with the log off: what a snapshot holds
        self._last_sync = time.monotonic()

    # ----------------------------------------------------------------- start
    def restore(self, start_empty: bool = False) -> Restored:
        """The store and sampler of the snapshot and the log after it; opens the log.

        Raises:
            SnapshotError: the snapshot is damaged or does not match (unless ``start_empty``).
            LogError: a log record is corrupt (unless ``start_empty``).
        """
        try:
            restored, first = self._restore()
        except (snapshot.SnapshotError, LogError) as exc:
            if not start_empty:
                raise
            aside = self._set_aside()
            log.warning("%s; starting empty as asked (the files are kept in %s)", exc, aside)
            restored, first = Restored(*self._fresh(), sampled=0), 0
        self._open_log(first)
        return restored

    def _fresh(self) -> tuple[FrameStore, Sampler]:
        cfg = self.config.replay
        store = FrameStore(cfg.capacity_transitions, self.config.world.frame_stack)
        return store, make_sampler(cfg)

    def _restore(self) -> tuple[Restored, int]:
        store, sampler = self._fresh()
        sampled = first = 0
        path = self.paths.replay_snapshot
        if path.exists():
            cfg = self.config.replay
            saved = snapshot.read(path, cfg.capacity_transitions, self.config.world.frame_stack)
            sampler.restore(saved.sampler, saved.store.size)
            store = saved.store
            if "sampled" in saved.extra:  # the rate limiter continues where it stopped
                sampled = int(saved.extra["sampled"][0])
            if "log_next" in saved.extra:
                first = int(saved.extra["log_next"][0])
            log.info("restored %d transitions from %s", store.size, path)
        self._replay(store, sampler, first)
        return Restored(store, sampler, sampled), first

    def _replay(self, store: FrameStore, sampler: Sampler, first: int) -> None:
        """Insert the chunks of segments ``first`` and up, in the order they were inserted."""
        start, before = time.monotonic(), store.inserted
        reader = LogReader(self.paths.replay_log, first)
        try:
            for record in reader:
                try:
                    chunk = decode(record.payload, Chunk)
                except WireError as exc:
                    where = f"{record.path}: record at offset {record.offset}"
                    raise LogError(
                        f"{where} is not a chunk of this version ({exc})", record.path
                    ) from exc
                try:
                    store_chunk(store, sampler, chunk)
                except Exception:  # fails as it failed when it arrived (was not acknowledged)
                    log.exception("%s: record at offset %d failed", record.path, record.offset)
        except LogError as exc:
            if self.config.replay.log_recovery != "keep-before-damage" or exc.path is None:
                raise
            self._keep_before(exc, exc.path, reader.records)
        if reader.records or reader.torn:
            log.info(
                "replayed %d chunks (%d transitions) from %s in %.2f s; %d torn records dropped",
                reader.records, store.inserted - before, self.paths.replay_log,
                time.monotonic() - start, len(reader.torn),
            )  # fmt: skip

    def _keep_before(self, exc: LogError, damaged: Path, kept: int) -> None:
        """``replay.log_recovery = "keep-before-damage"``: every record before the damage is
        restored already; the damaged segment and every later one are moved aside, said
        loudly (what they held after the damage is lost, acknowledged or not)."""
        number = int(damaged.name.removesuffix(SUFFIX))
        aside = self._aside_folder() / self.paths.replay_log.name
        aside.mkdir(parents=True, exist_ok=True)
        moved = [n for n in segment_numbers(self.paths.replay_log) if n >= number]
        for n in moved:
            segment_path(self.paths.replay_log, n).rename(aside / segment_path(aside, n).name)
        log.error(
            "%s; replay.log_recovery = keep-before-damage: kept the %d records before it, "
            "LOST what the damaged segment held after it and %d later segments (moved to %s)",
            exc, kept, len(moved) - 1, aside,
        )  # fmt: skip

    def _aside_folder(self) -> Path:
        return self.paths.replay_damaged / f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"

    def _set_aside(self) -> Path:
        """Move the snapshot and the log into a new folder under ``replay-damaged/``."""
        aside = self._aside_folder()
        aside.mkdir(parents=True, exist_ok=True)
        for path in (self.paths.replay_snapshot, self.paths.replay_log):
            if path.exists():
                path.rename(aside / path.name)
        return aside

    def _open_log(self, first: int) -> None:
        cfg, folder = self.config.replay, self.paths.replay_log
        delete_segments(folder, first)  # held by the snapshot
        self._log_next = max([first - 1, *segment_numbers(folder)]) + 1
        if cfg.log_enabled:
            self.log = SegmentWriter(folder, self._log_next, durable=cfg.fsync != "never")

    # ----------------------------------------------------------------- inserts
    def append(self, payload: bytes) -> None:
        """Log a chunk's wire bytes (under the replay's lock, before the chunk is stored).

        Raises:
            OSError: the log cannot take it; nothing of it is left in the log.
        """
        if self.log is not None:
            self.log.append(payload)

    def commit(self) -> None:
        """Before an acknowledgement: with ``replay.fsync = "always"``, fsync the log."""
        if self.log is not None and self.config.replay.fsync == "always":
            self.log.sync()

    def sync_if_due(self, now: float) -> None:
        """With ``replay.fsync = "interval"``: fsync the log every ``fsync_interval_s``.

        Raises:
            OSError: the fsync failed (it is tried again next time).
        """
        cfg = self.config.replay
        if (
            self.log is None
            or cfg.fsync != "interval"
            or now - self._last_sync < cfg.fsync_interval_s
        ):
            return
        self._last_sync = now
        self.log.sync()

    @property
    def log_bytes(self) -> int:
        """Bytes logged since the last snapshot began."""
        return self.log.bytes_since_rotate if self.log is not None else 0

    # ----------------------------------------------------------------- snapshots
    def freeze(
        self,
        store: FrameStore,
        sampler: Sampler,
        sampled: int,
        into: dict[str, npt.NDArray[Any]] | None = None,
    ) -> Frozen:
        """Under the replay's lock: start a new log segment and copy what the snapshot keeps
        (into ``store.state_buffers()``, made before the lock was taken, when given).

        Raises:
            OSError: the new segment cannot be created.
        """
        log_next = self.log.rotate() if self.log is not None else self._log_next
        return Frozen(store.state(into), sampler.state(), sampled, log_next)

    def write(self, frozen: Frozen) -> int:
        """Outside the lock: write the snapshot durably, then delete the log segments it holds;
        returns its size in bytes.

        Raises:
            OSError: the snapshot cannot be written (the previous one and the log are kept).
        """
        extra = {
            "sampled": np.array([frozen.sampled], dtype=np.int64),
            "log_next": np.array([frozen.log_next], dtype=np.int64),
        }
        size = snapshot.write_state(self.paths.replay_snapshot, frozen.state, frozen.sampler, extra)
        delete_segments(self.paths.replay_log, frozen.log_next)
        return size

    def close(self, sync: bool) -> None:
        """Close the log, after an fsync when ``sync`` (and the log is durable)."""
        if self.log is not None:
            if sync:
                self.log.sync()
            self.log.close()
