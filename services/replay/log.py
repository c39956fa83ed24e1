"""The replay's log: every chunk the replay accepts, as it arrived, in numbered segment files.

An acknowledgement is a promise that the chunk is kept, so the replay appends the chunk's wire
bytes here before it acknowledges them, and a start replays the segments written after the
newest snapshot through the same insert path (:func:`~services.replay.durability.store_chunk`).

Files: ``<folder>/<number:016d>.seg``, numbered up from 0 in the order they are written. A
segment is a 16-byte header (``MAGIC``, then its number as 8 bytes little-endian) followed by
records::

    length (4 bytes LE) | CRC32 of the payload (4) | CRC32 of those 8 bytes (4) | payload

The payload is the chunk's msgpack bytes exactly as the replay received them. A record is one
``writev`` on an unbuffered descriptor opened with ``O_APPEND``: once the call returns the record
is in the page cache and survives the process being killed; :meth:`SegmentWriter.sync` (fsync)
makes it survive a power loss as well. A write that fails (a full disk) is cut off again, so no
partial record is left between whole ones.

Reading (:class:`LogReader`) yields the records in order and sorts damage into two kinds:

- a **torn tail**, what a kill or a power loss in the middle of a write leaves: the segment ends
  inside a record (a short header, or fewer payload bytes than its length), or its last record
  fails its CRC, or only zero bytes follow the last whole record. Such a record was never
  acknowledged; it is dropped with a warning and counted in :attr:`LogReader.torn`.
- anything else (a header failing its own CRC, a record failing its CRC with more after it, a
  wrong magic or number) is **corruption**: :class:`LogError`, naming the file and the offset.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

log = logging.getLogger("tfd.replay")
MAGIC = b"TFDLOG\x01\n"
SEGMENT_HEADER = struct.Struct("<8sQ")  # magic, segment number
LENGTHS = struct.Struct("<II")  # payload length, CRC32 of the payload
RECORD_HEADER = LENGTHS.size + 4  # ... then the CRC32 of those 8 bytes
MAX_RECORD = 64 * 1024 * 1024  # the wire's largest message
SUFFIX = ".seg"
_READ_BUFFER = 1 << 20


class LogError(ValueError):
    """A damaged log record that is not a torn tail; the message names the file and offset,
    ``path`` the segment (None where no one segment is at fault)."""

    def __init__(self, message: str, path: Path | None = None) -> None:
        super().__init__(message)
        self.path = path


def segment_path(folder: Path, number: int) -> Path:
    return folder / f"{number:016d}{SUFFIX}"


def segment_numbers(folder: Path) -> list[int]:
    """The numbers of the segments in ``folder``, ascending (none if there is no folder)."""
    if not folder.is_dir():
        return []
    names = (p.name.removesuffix(SUFFIX) for p in folder.iterdir() if p.name.endswith(SUFFIX))
    return sorted(int(n) for n in names if n.isdigit())


def fsync_dir(folder: Path) -> None:
    """Make the creations, renames and deletions in ``folder`` survive a power loss."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def delete_segments(folder: Path, below: int) -> int:
    """Delete the segments numbered under ``below`` (a snapshot holds what they held); returns
    how many."""
    doomed = [n for n in segment_numbers(folder) if n < below]
    for number in doomed:
        segment_path(folder, number).unlink(missing_ok=True)
    if doomed:
        fsync_dir(folder)
    return len(doomed)


def record_header(payload: bytes) -> bytes:
    lengths = LENGTHS.pack(len(payload), zlib.crc32(payload))
    return lengths + struct.pack("<I", zlib.crc32(lengths))


@dataclass(frozen=True)
class Record:
    """One record read back: where it starts and its payload."""

    path: Path
    offset: int
    payload: bytes


@dataclass
class LogReader:
    """The records of the segments of ``folder`` numbered ``first`` and up, in order::

    reader = LogReader(folder, first=snapshot_log_next)
    for record in reader:
        insert(decode(record.payload, Chunk))
    reader.torn  # [(segment, offset)] of the torn tails dropped

    Iterating raises :class:`LogError` at a corrupt record.
    """

    folder: Path
    first: int = 0
    torn: list[tuple[Path, int]] = field(default_factory=list)
    records: int = 0
    payload_bytes: int = 0

    def __iter__(self) -> Iterator[Record]:
        for number in segment_numbers(self.folder):
            if number >= self.first:
                yield from self._segment(number)

    def _segment(self, number: int) -> Iterator[Record]:
        path = segment_path(self.folder, number)
        with open(path, "rb", buffering=_READ_BUFFER) as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(SEGMENT_HEADER.size)
            if len(head) < SEGMENT_HEADER.size:
                self._torn(path, 0, "a segment header cut short")
                return
            magic, found = SEGMENT_HEADER.unpack(head)
            if magic != MAGIC or found != number:
                raise LogError(
                    f"{path}: not replay log segment {number} (bad header at offset 0)", path
                )
            at = SEGMENT_HEADER.size
            while at < size:
                payload = self._record(f, path, at, size)
                if payload is None:
                    return
                self.records += 1
                self.payload_bytes += len(payload)
                yield Record(path, at, payload)
                at += RECORD_HEADER + len(payload)

    def _record(self, f: BinaryIO, path: Path, at: int, size: int) -> bytes | None:
        """The payload of the record at offset ``at``; ``None`` for a torn tail."""
        head = f.read(RECORD_HEADER)
        if len(head) < RECORD_HEADER:
            self._torn(path, at, "a record header cut short")
            return None
        length, crc = LENGTHS.unpack_from(head)
        if struct.unpack_from("<I", head, LENGTHS.size)[0] != zlib.crc32(head[: LENGTHS.size]):
            if head.count(0) == len(head) and _only_zeros(f):
                self._torn(path, at, "zero bytes after the last record")
                return None
            raise LogError(f"{path}: corrupt record header at offset {at}", path)
        if not 0 < length <= MAX_RECORD:
            raise LogError(f"{path}: record at offset {at} claims {length} bytes", path)
        end = at + RECORD_HEADER + length
        if end > size:
            self._torn(path, at, f"a record of {length} bytes cut short")
            return None
        payload = f.read(length)
        if zlib.crc32(payload) != crc:
            if end == size:
                self._torn(path, at, "a last record failing its checksum")
                return None
            raise LogError(f"{path}: record at offset {at} fails its checksum", path)
        return payload

    def _torn(self, path: Path, at: int, what: str) -> None:
        log.warning("%s: dropped %s at offset %d (never acknowledged)", path, what, at)
        self.torn.append((path, at))


def _only_zeros(f: BinaryIO) -> bool:
    while block := f.read(_READ_BUFFER):
        if block.count(0) != len(block):
            return False
    return True


class SegmentWriter:
    """Appends records to segment ``number`` of ``folder`` and up; a new segment at each
    :meth:`rotate`. :meth:`append` and :meth:`rotate` keep the caller's order (the replay calls
    both under its store lock); :meth:`sync` may run on any thread, outside that lock. With
    ``durable`` false nothing is ever synced (``replay.fsync = "never"``).

    Example::

        writer = SegmentWriter(folder, number=next_free)
        writer.append(payload)        # in the page cache when it returns
        writer.sync()                 # on disk when it returns
        covered = writer.rotate()     # segments below `covered` are complete
        delete_segments(folder, covered)  # once a snapshot holds what they held

    Raises:
        FileExistsError: segment ``number`` exists already.
        OSError: the segment cannot be created or written.
    """

    def __init__(self, folder: Path, number: int, durable: bool = True) -> None:
        if not folder.is_dir():
            folder.mkdir(parents=True)
            if durable:
                fsync_dir(folder.parent)  # the folder itself survives a power loss
        self.folder = folder
        self.number = number
        self.durable = durable
        self.bytes_since_rotate = 0  # record bytes written to the current segment
        self._lock = threading.Lock()
        self._retired: list[int] = []  # rotated segments written since the last sync
        self._dirty = False  # the current segment was written since the last sync
        self._new_files = True  # created since the last sync (the folder needs its fsync)
        self._cut = False  # a failed write could not be cut off: go on in a new segment
        self._fd = self._create(number)

    def _create(self, number: int) -> int:
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | os.O_CLOEXEC
        path = segment_path(self.folder, number)
        fd = os.open(path, flags, 0o644)
        try:
            _write_all(fd, [SEGMENT_HEADER.pack(MAGIC, number)])
        except OSError:
            os.close(fd)
            path.unlink(missing_ok=True)  # an empty segment would block the next try (EEXIST)
            raise
        self._new_files = True
        return fd

    def append(self, payload: bytes) -> None:
        """Write one record; it survives a kill of this process once this returns.

        Raises:
            OSError: the record could not be written (none of it is left between records).
        """
        head = record_header(payload)
        with self._lock:
            if self._cut:
                self._switch()
            start = os.lseek(self._fd, 0, os.SEEK_END)
            try:
                _write_all(self._fd, [head, payload])
            except OSError:
                try:
                    os.ftruncate(self._fd, start)
                except OSError:
                    self._cut = True  # the partial record stays the torn tail of its segment
                raise
            self._dirty = True
            self.bytes_since_rotate += len(head) + len(payload)

    def _switch(self) -> None:
        fd = self._create(self.number + 1)
        os.close(self._fd)
        if self.durable and (self._dirty or self._cut):
            self._retired.append(self.number)
        self._fd, self.number = fd, self.number + 1
        self._dirty = self._cut = False
        self.bytes_since_rotate = 0

    def rotate(self) -> int:
        """Go on in a new segment; returns its number: every earlier segment is complete."""
        with self._lock:
            self._switch()
            return self.number

    def sync(self) -> None:
        """fsync what was written before this call (and the folder, for new segments); a
        rotated segment deleted meanwhile needs nothing."""
        with self._lock:
            if not self.durable:
                return
            fds = [os.dup(self._fd)] if self._dirty else []
            retired, self._retired, self._dirty = self._retired, [], False
            new_files, self._new_files = self._new_files, False
        try:
            for number in retired:
                with contextlib.suppress(FileNotFoundError):
                    fds.append(os.open(segment_path(self.folder, number), os.O_RDONLY))
            for fd in fds:
                os.fsync(fd)
            if new_files:
                fsync_dir(self.folder)
        except OSError:
            with self._lock:
                self._dirty = self._new_files = True  # try again at the next sync
                self._retired += retired
            raise
        finally:
            for fd in fds:
                os.close(fd)

    def close(self) -> None:
        """Close the current segment (without an fsync: :meth:`sync` first if it matters)."""
        with self._lock:
            os.close(self._fd)


def _write_all(fd: int, parts: list[bytes]) -> None:
    views = [memoryview(p) for p in parts if p]
    while views:
        done = os.writev(fd, views)
        while views and done >= len(views[0]):
            done -= len(views[0])
            views.pop(0)
        if views:
            views[0] = views[0][done:]
