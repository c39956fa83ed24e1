"""An actor's write-ahead spool: every chunk is written here before it is sent, and marked done
once the replay has acknowledged (or refused) it, so a killed actor loses at most the chunk it
was building.

The file (``runs/<run>/actor-<id>.spool``) is a sequence of records ``kind (1 byte) | length
(4 bytes, little-endian) | CRC32 of the payload (4 bytes) | payload``: kind ``C`` holds a chunk's
wire bytes, kind ``D`` the ``(incarnation, seq)`` of a chunk that is done. A write is one
``write`` call on an unbuffered file, so it is in the page cache (and survives SIGKILL) as soon as
it returns; a torn last record (a power loss, a kill mid-write) fails its length or checksum and
is ignored — it was never sent. When nothing is pending the file is truncated, so it stays
small. On start, :func:`recover` returns the chunks that were never marked done, oldest first:
the actor sends them before anything new (with their own incarnation and sequence numbers, so
the replay's duplicate filter recognises any it had already stored). A record a full disk
refuses is cut off again and the chunk is sent from memory only; the spool says so in
:attr:`Spool.disk` (the actor's status) and takes records again once there is space.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import threading
import time
import zlib
from pathlib import Path

from common.diskspace import DiskState, is_disk_full
from common.wire import Chunk, WireError, decode, encode

log = logging.getLogger("tfd.actor")
HEADER = struct.Struct("<cII")  # kind, payload length, CRC32
DONE = struct.Struct("<qq")  # incarnation, seq
MAX_RECORD = 64 * 1024 * 1024
ChunkId = tuple[int, int]


def _id(chunk: Chunk) -> ChunkId:
    return (chunk.incarnation, chunk.seq)


def _records(data: bytes) -> list[tuple[bytes, bytes]]:
    """The complete, intact records of ``data`` up to the first torn or corrupt one."""
    out, at = [], 0
    while at + HEADER.size <= len(data):
        kind, length, crc = HEADER.unpack_from(data, at)
        body = data[at + HEADER.size : at + HEADER.size + length]
        if length > MAX_RECORD or len(body) < length or zlib.crc32(body) != crc:
            break
        out.append((kind, body))
        at += HEADER.size + length
    return out


def recover(path: Path, max_bytes: int | None = None) -> list[Chunk]:
    """The chunks spooled at ``path`` and never marked done, oldest first (none if no file);
    past ``max_bytes`` of them (``actor.spool_max_bytes``) the oldest are dropped, counted in
    one log line."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    pending: dict[ChunkId, tuple[Chunk, int]] = {}
    for kind, body in _records(data):
        if kind == b"C":
            try:
                chunk = decode(body, Chunk)
            except WireError as exc:  # written by another version: nothing to resend
                log.warning("%s: a spooled chunk cannot be read (%s); skipped", path, exc)
                continue
            pending[_id(chunk)] = (chunk, len(body))
        elif kind == b"D" and len(body) == DONE.size:
            pending.pop(DONE.unpack(body), None)
    kept = list(pending.values())
    total, dropped = sum(size for _, size in kept), 0
    while max_bytes is not None and kept and total > max_bytes:
        total -= kept.pop(0)[1]
        dropped += 1
    if dropped:
        log.warning(
            "%s: %d oldest undelivered chunks dropped (the spool keeps at most %d bytes: "
            "actor.spool_max_bytes)", path, dropped, max_bytes,
        )  # fmt: skip
    return [chunk for chunk, _ in kept]


class Spool:
    """The open spool of one actor; thread-safe (the step loop adds, the sender marks done)."""

    def __init__(self, path: Path, pending: list[Chunk] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._lock = threading.Lock()
        self._pending = {_id(c) for c in pending or []}
        self._file = open(path, "ab", buffering=0)  # noqa: SIM115 - held for the actor's life
        self.disk = DiskState()  # "spool" while a full disk refuses its records
        if not self._pending:
            self._file.truncate(0)

    def _write(self, kind: bytes, body: bytes) -> bool:
        """Append one record; False when the disk is full (said once a minute; the partial
        record cut off again, so none is left between whole ones)."""
        data = HEADER.pack(kind, len(body), zlib.crc32(body)) + body
        fd = self._file.fileno()
        start = os.lseek(fd, 0, os.SEEK_END)
        try:
            done = 0
            while done < len(data):
                done += os.write(fd, data[done:])
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            with contextlib.suppress(OSError):
                os.ftruncate(fd, start)
            self.disk.say_failed(log, time.monotonic(), "spool", self.path.parent)
            return False  # the chunk is sent from memory only
        self.disk.say_written(log, time.monotonic(), "spool")
        return True

    def add(self, chunk: Chunk) -> None:
        """Record ``chunk`` before it is sent (on a full disk it is sent without; see
        :attr:`disk`)."""
        with self._lock:
            if self._write(b"C", encode(chunk)):
                self._pending.add(_id(chunk))

    def done(self, chunk: Chunk) -> None:
        """``chunk`` was acknowledged (or refused, or dropped): it need never be sent again (a
        mark a full disk refuses costs at most a resend the replay sees as a duplicate)."""
        with self._lock:
            if _id(chunk) not in self._pending:
                return
            self._pending.discard(_id(chunk))
            if self._pending:
                self._write(b"D", DONE.pack(*_id(chunk)))
            else:  # nothing pending: start the file afresh
                self._file.truncate(0)

    def __len__(self) -> int:
        return len(self._pending)

    def close(self) -> None:
        with self._lock:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
