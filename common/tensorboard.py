"""TensorBoard event files, written without TensorFlow, TensorBoard or protobuf installed.

An event file is a sequence of TFRecords, each an ``Event`` protocol buffer: the first carries
``file_version = "brain.Event:2"``, every other one the wall time, a step and a ``Summary`` of
scalar values (``tag``, ``simple_value``). A TFRecord is the payload's length (uint64,
little-endian), the masked CRC-32C of those 8 bytes, the payload and its masked CRC-32C.
The few protobuf fields this needs are encoded here by hand (varints, fixed-width numbers,
length-delimited fields), so a run's record needs no package beyond the standard library:
TensorBoard (a dev dependency, ``tests/test_tensorboard.py`` reads the files back with its
own reader) is only needed to look at them, ``tensorboard --logdir runs``.

Files are named ``events.out.tfevents.<unix time>.<host>.<pid>.<n>`` (``n`` zero-padded, so that
names sort in the order they were made), TensorBoard's pattern, one per writer; a resumed run adds a
file beside the old ones and TensorBoard reads them together. Every record is flushed as it is
written, so a live run's curves follow in TensorBoard."""

from __future__ import annotations

import contextlib
import itertools
import os
import socket
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO

FILE_VERSION = b"brain.Event:2"
_counter = itertools.count()


def _crc32c_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), the checksum of TFRecords."""
    c = 0xFFFFFFFF
    for byte in data:
        c = _TABLE[(c ^ byte) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC: rotated right by 15 bits plus a constant."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record(payload: bytes) -> bytes:
    """One TFRecord holding ``payload``."""
    length = struct.pack("<Q", len(payload))
    return (
        length
        + struct.pack("<I", masked_crc(length))
        + payload
        + struct.pack("<I", masked_crc(payload))
    )


def _varint(value: int) -> bytes:
    if value < 0:
        raise ValueError(f"a step must be >= 0, got {value}")
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, wire_type: int) -> bytes:
    return _varint(number << 3 | wire_type)


def _bytes_field(number: int, data: bytes) -> bytes:
    return _field(number, 2) + _varint(len(data)) + data


def scalar_event(wall_time: float, step: int, values: Mapping[str, float]) -> bytes:
    """An ``Event`` (wall_time = 1, step = 2, summary = 5) whose ``Summary`` holds one
    ``Value`` (tag = 1, simple_value = 2) per item of ``values``."""
    summary = b"".join(
        _bytes_field(
            1, _bytes_field(1, tag.encode()) + _field(2, 5) + struct.pack("<f", float(value))
        )
        for tag, value in values.items()
    )
    return (
        _field(1, 1)
        + struct.pack("<d", wall_time)
        + _field(2, 0)
        + _varint(step)
        + _bytes_field(5, summary)
    )


def version_event(wall_time: float) -> bytes:
    """The first event of a file: its format (file_version = 3)."""
    return _field(1, 1) + struct.pack("<d", wall_time) + _bytes_field(3, FILE_VERSION)


class EventWriter:
    """Scalars into a new event file in ``folder`` (made if missing).

    The curves are derived from the run record, so a write the disk refuses (full) drops that
    one event, counted in :attr:`dropped`, and cuts the file back to its last whole record: no
    torn record is left between whole ones, and the next event goes on once there is space."""

    def __init__(self, folder: Path) -> None:
        now = time.time()
        host, pid = socket.gethostname(), os.getpid()
        self.path = folder / f"events.out.tfevents.{int(now)}.{host}.{pid}.{next(_counter):06d}"
        self.dropped = 0
        self._file: BinaryIO | None = None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
        except OSError:
            return  # no curves for this writer; the run record itself says what failed
        self._write(version_event(now))

    def scalars(self, step: int, values: Mapping[str, float | None]) -> None:
        """Every value that is not None, at ``step``, in one event."""
        known = {tag: v for tag, v in values.items() if v is not None}
        if known:
            self._write(scalar_event(time.time(), step, known))

    def _write(self, event: bytes) -> None:
        if self._file is None:
            self.dropped += 1
            return
        at, data = self._file.tell(), record(event)
        try:
            whole = self._file.write(data) == len(data)  # unbuffered: one write, at the end
        except OSError:
            whole = False
        if not whole:
            self.dropped += 1
            with contextlib.suppress(OSError):
                self._file.truncate(at)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
