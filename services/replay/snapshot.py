"""Replay snapshots: the whole store (and the sampler's priorities) in one file, no pickle.

What is saved is what :meth:`FrameStore.state` and :meth:`Sampler.state` return, and a store is
rebuilt with :meth:`FrameStore.restore`. Layout: ``MAGIC``, an 8-byte little-endian header
length, a JSON header (format version, the SHA-256 of the body, the name, dtype, shape and offset
of every array, and the store's scalars and stream maps), then the body: the raw arrays one after
another. Frame blobs are stored concatenated, after their lengths; the sampler's tree and largest
priority, and the caller's own arrays, as ``extra.NAME``.

:func:`write_state` takes a state already copied (the replay copies it under its lock and writes
outside it): it streams the body in batches of about ``BATCH_BYTES`` (no joined copy of every
blob), writes ``PATH.tmp``, fsyncs it, renames it over ``PATH`` and fsyncs the folder, so a crash
at any point leaves either the previous snapshot or the new one, whole. :func:`read` reads each
array straight into its buffer and the blobs in batches, so its peak memory stays close to the
file's size. A file that fails any check raises :class:`SnapshotError` and is left where it is.
A file written before the store kept each transition's acting weights version (no ``versions``
array) restores with every version unknown (-1).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from services.replay.log import fsync_dir
from services.replay.sampler import Sampler, SamplerState
from services.replay.storage import RING_ARRAYS, FrameStore, StoreState

MAGIC = b"TFDSNAP\x01"
VERSION = 1
SAMPLER_ARRAYS = ("tree", "max_priority")  # stored as extra.tree, extra.max_priority
BLOBS = ("top", "fpv")  # frame blobs, concatenated; their lengths are the arrays NAME_len
BATCH_BYTES = 1 << 20
_PIECE = 32_768  # list items converted at a time
_NUMERIC = "biuf"  # the dtype kinds a snapshot may hold: no objects


class SnapshotError(ValueError):
    """A snapshot that cannot be restored; the message names the file and the problem."""


class Snapshot(NamedTuple):
    """What :func:`read` gives back."""

    store: FrameStore
    sampler: SamplerState  # empty if written without a sampler or by a uniform one
    extra: dict[str, npt.NDArray[Any]]  # the caller's own arrays, by name


def _key_to_json(key: Any) -> Any:
    return {"t": list(key)} if isinstance(key, tuple) else key


def _key_from_json(obj: Any) -> Any:
    return tuple(obj["t"]) if isinstance(obj, dict) else obj


def _int64s(values: list[Any], of: Callable[[Any], int] | None = None) -> npt.NDArray[np.int64]:
    """``values`` (or ``of`` each) as int64, converted a piece at a time: a single C loop over
    a whole store would hold the GIL for tens of milliseconds, and the replay's workers need it
    while a snapshot is written."""
    out = np.empty(len(values), dtype=np.int64)
    for start in range(0, len(values), _PIECE):
        piece = values[start : start + _PIECE]
        out[start : start + len(piece)] = list(map(of, piece)) if of is not None else piece
    return out


def _runs(lengths: npt.NDArray[np.int64]) -> Iterator[tuple[int, int, int]]:
    """Consecutive runs ``(start, stop, bytes)`` of blobs of about ``BATCH_BYTES`` (one blob at
    least), so blobs are joined and split a batch at a time, never all at once."""
    ends = np.cumsum(lengths)
    start = 0
    while start < len(lengths):
        base = int(ends[start - 1]) if start else 0
        stop = max(int(np.searchsorted(ends, base + BATCH_BYTES, side="right")), start + 1)
        yield start, stop, int(ends[stop - 1]) - base
        start = stop


def _split(data: bytes | memoryview, lengths: npt.NDArray[np.int64]) -> list[bytes]:
    """``data`` cut into blobs of ``lengths`` (slices of ``bytes`` are their own copies)."""
    ends = np.cumsum(lengths).tolist()
    starts = [0, *ends][: len(ends)]
    return [bytes(data[a:b]) for a, b in zip(starts, ends, strict=True)]


def _checksum(header: dict[str, Any], body: memoryview | None = None) -> Any:
    """SHA-256 over the header's state (all but the checksum itself) and then the body."""
    digest = hashlib.sha256()
    state = {k: v for k, v in header.items() if k != "sha256"}
    digest.update(json.dumps(state, sort_keys=True).encode())
    if body is not None:
        digest.update(body)
    return digest


def _bytes_of(array: npt.NDArray[Any]) -> memoryview:
    """The raw bytes of a contiguous array, without a copy."""
    return array.reshape(-1).view(np.uint8).data


def _arrays(
    state: StoreState, sampler: SamplerState, extra: dict[str, npt.NDArray[Any]]
) -> dict[str, npt.NDArray[Any]]:
    """Every array of the body but the blobs themselves, by name, contiguous, in file order."""
    arrays: dict[str, npt.NDArray[Any]] = {name: getattr(state, name) for name in RING_ARRAYS}
    arrays |= {
        "top_len": _int64s(state.top, len), "fpv_len": _int64s(state.fpv, len),
        "count": _int64s(state.count), "free": _int64s(state.free),
    }  # fmt: skip
    if clash := set(extra) & set(SAMPLER_ARRAYS):
        raise ValueError(f"extra arrays {sorted(clash)} are the sampler's names")
    for name, value in extra.items():
        arrays[f"extra.{name}"] = value
    if sampler.tree is not None:
        arrays["extra.tree"] = sampler.tree
        arrays["extra.max_priority"] = np.array([sampler.max_priority])
    return {name: np.ascontiguousarray(value) for name, value in arrays.items()}


def _header(state: StoreState, arrays: dict[str, npt.NDArray[Any]]) -> dict[str, Any]:
    """The JSON header without its checksum: array specs, scalars and stream maps."""
    specs, offset = {}, 0
    for name, array in arrays.items():
        specs[name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset}
        offset += array.nbytes
    for name in BLOBS:  # last, after their lengths
        total = int(arrays[f"{name}_len"].sum())
        specs[name] = {"dtype": "|u1", "shape": [total], "offset": offset}
        offset += total
    return {
        "version": VERSION,
        "arrays": specs,
        "capacity": state.capacity, "depth": state.frame_stack, "size": state.size,
        "inserted": state.inserted, "frame_bytes": state.frame_bytes,
        "windows": [[_key_to_json(k), v] for k, v in state.windows.items()],
        "last": [[_key_to_json(k), v] for k, v in state.last.items()],
        "streams": [[_key_to_json(k), list(v)] for k, v in state.streams.items()],
        "seen": [list(row) for row in state.seen],  # (actor, incarnation, floor, high, missing)
    }  # fmt: skip


def write(
    path: Path,
    store: FrameStore,
    sampler: Sampler | None = None,
    extra: dict[str, npt.NDArray[Any]] | None = None,
) -> int:
    """:func:`write_state` of what ``store`` and ``sampler`` hold now, and the ``extra`` arrays
    (e.g. counters); returns the size in bytes (raises as :func:`write_state` does)."""
    sampler_state = sampler.state() if sampler is not None else SamplerState()
    return write_state(path, store.state(), sampler_state, extra or {})


def write_state(
    path: Path, state: StoreState, sampler: SamplerState, extra: dict[str, npt.NDArray[Any]]
) -> int:
    """Write ``state`` (from :meth:`FrameStore.state`), the sampler's and the ``extra`` arrays
    to ``path`` atomically and durably; returns the size in bytes. Nothing here touches a live
    store, so the caller need hold no lock.

    Raises:
        ValueError: an ``extra`` name is one of :data:`SAMPLER_ARRAYS`.
        OSError: the file cannot be written (the previous snapshot is kept, the temporary
            file removed).
    """
    arrays = _arrays(state, sampler, extra)
    header = _header(state, arrays)
    digest = _checksum(header)
    header["sha256"] = "0" * digest.digest_size * 2  # its place, filled in after the body
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp, "wb") as f:
            head = json.dumps(header).encode()
            f.write(MAGIC + struct.pack("<Q", len(head)) + head)
            size = len(MAGIC) + 8 + len(head)
            for part in _body(state, arrays):
                digest.update(part)
                f.write(part)
                size += len(part)
            header["sha256"] = digest.hexdigest()
            f.seek(len(MAGIC) + 8)
            f.write(json.dumps(header).encode())  # as long as the placeholder was
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)  # a half-written snapshot would hold the space it took
        raise
    fsync_dir(path.parent)
    return size


def _body(state: StoreState, arrays: dict[str, npt.NDArray[Any]]) -> Iterator[bytes | memoryview]:
    """The body in file order: each array without a copy, then the blobs a batch at a time."""
    for array in arrays.values():
        yield _bytes_of(array)
    for name in BLOBS:
        blobs: list[bytes] = getattr(state, name)
        for start, stop, _ in _runs(arrays[f"{name}_len"]):
            yield b"".join(blobs[start:stop])


def read(path: Path, capacity: int | None = None, frame_stack: int | None = None) -> Snapshot:
    """Restore a store, the sampler's state and the extra arrays from ``path``; check everything
    first (``capacity`` and ``frame_stack``, when given, must be the snapshot's).

    Raises:
        SnapshotError: the file is missing, unreadable, damaged, of another format version, or of
            another capacity or frame stack; the message names the file and the problem.
    """
    try:
        with open(path, "rb") as f:
            header, arrays, blobs = _load(f, path, capacity, frame_stack)
        return _build(header, arrays, blobs)
    except SnapshotError:
        raise
    except OSError as exc:
        raise SnapshotError(f"{path}: cannot read snapshot ({exc.strerror})") from exc
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise SnapshotError(f"{path}: damaged snapshot ({exc.__class__.__name__}: {exc})") from exc


def _load(
    f: io.BufferedReader, path: Path, capacity: int | None, frame_stack: int | None
) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]], dict[str, list[bytes]]]:
    """The checked header, the body's arrays by name and the blob lists."""
    header = _read_header(f, path, capacity, frame_stack)
    specs = sorted(header["arrays"].items(), key=lambda item: int(item[1]["offset"]))
    _check_layout(path, specs, os.fstat(f.fileno()).st_size - f.tell())
    digest = _checksum(header)
    arrays: dict[str, npt.NDArray[Any]] = {}
    blobs: dict[str, list[bytes]] = {}
    for name, spec in specs:
        lengths = arrays.get(f"{name}_len") if name in BLOBS else None
        if lengths is not None:
            blobs[name] = _read_blobs(f, path, lengths, _nbytes(spec), digest)
        else:
            arrays[name] = _read_array(f, path, spec, digest)
    if digest.hexdigest() != header.get("sha256"):
        raise SnapshotError(f"{path}: checksum mismatch: the snapshot is corrupt")
    for name in BLOBS:
        if name not in blobs:  # written with the blobs before their lengths
            blobs[name] = _split(_bytes_of(arrays.pop(name)), arrays[f"{name}_len"])
    return header, arrays, blobs


def _read_header(
    f: io.BufferedReader, path: Path, capacity: int | None, frame_stack: int | None
) -> dict[str, Any]:
    if f.read(len(MAGIC)) != MAGIC:
        raise SnapshotError(f"{path}: not a tfdueling replay snapshot (bad magic)")
    try:
        (length,) = struct.unpack("<Q", f.read(8))
        if length > os.fstat(f.fileno()).st_size:
            raise ValueError(f"a header of {length} bytes")
        header = json.loads(f.read(length))
    except (struct.error, ValueError) as exc:
        raise SnapshotError(f"{path}: damaged snapshot header ({exc})") from exc
    if not isinstance(header, dict):
        raise SnapshotError(f"{path}: damaged snapshot header (not an object)")
    if header.get("version") != VERSION:
        raise SnapshotError(
            f"{path}: snapshot version {header.get('version')!r}, expected {VERSION}"
        )
    if capacity is not None and header["capacity"] != capacity:
        raise SnapshotError(
            f"{path}: snapshot capacity {header['capacity']} != configured {capacity}"
        )
    if frame_stack is not None and header["depth"] != frame_stack:
        raise SnapshotError(
            f"{path}: snapshot frame stack {header['depth']} != configured {frame_stack}"
        )
    return header


def _nbytes(spec: dict[str, Any]) -> int:
    dtype = np.dtype(spec["dtype"])
    if dtype.kind not in _NUMERIC:
        raise ValueError(f"dtype {dtype} is not a number type")
    return int(dtype.itemsize) * int(np.prod(spec["shape"], dtype=np.int64))


def _check_layout(path: Path, specs: list[tuple[str, dict[str, Any]]], body: int) -> None:
    """The arrays follow one another and fill the body exactly (before anything is allocated)."""
    offset = 0
    for name, spec in specs:
        if spec["offset"] != offset or min(spec["shape"], default=0) < 0:
            raise SnapshotError(f"{path}: damaged snapshot (array {name} out of place)")
        offset += _nbytes(spec)
    if offset != body:
        raise SnapshotError(f"{path}: damaged snapshot ({offset} bytes of arrays in {body})")


def _read_array(
    f: io.BufferedReader, path: Path, spec: dict[str, Any], digest: Any
) -> npt.NDArray[Any]:
    out = np.empty(spec["shape"], np.dtype(spec["dtype"]))
    view = _bytes_of(out)
    if f.readinto(view) != len(view):
        raise SnapshotError(f"{path}: the snapshot is cut short")
    digest.update(view)
    return out


def _read_blobs(
    f: io.BufferedReader, path: Path, lengths: npt.NDArray[np.int64], nbytes: int, digest: Any
) -> list[bytes]:
    if (lengths < 0).any() or int(lengths.sum()) != nbytes:
        raise SnapshotError(f"{path}: damaged snapshot (blob lengths do not add up)")
    blobs: list[bytes] = []
    for start, stop, size in _runs(lengths):
        data = f.read(size)
        if len(data) != size:
            raise SnapshotError(f"{path}: the snapshot is cut short")
        digest.update(data)
        blobs += _split(data, lengths[start:stop])
    return blobs


def _build(
    header: dict[str, Any], arrays: dict[str, npt.NDArray[Any]], blobs: dict[str, list[bytes]]
) -> Snapshot:
    """The store restored from its saved state, the sampler's state, the extra arrays."""
    state = StoreState(
        capacity=header["capacity"], frame_stack=header["depth"], size=header["size"],
        inserted=header["inserted"], frame_bytes=header["frame_bytes"],
        refs=arrays["refs"], actions=arrays["actions"], rewards=arrays["rewards"],
        terminal=arrays["terminal"], ids=arrays["ids"], next_ids=arrays["next_ids"],
        versions=arrays.get("versions", np.full(header["capacity"], -1, np.int32)),
        top=blobs["top"], fpv=blobs["fpv"],
        count=arrays["count"].tolist(), free=arrays["free"].tolist(),
        windows={_key_from_json(k): list(v) for k, v in header["windows"]},
        last={_key_from_json(k): int(v) for k, v in header["last"]},
        streams={_key_from_json(k): (v[0], v[1]) for k, v in header["streams"]},
        seen=[(a, i, floor, high, list(gaps)) for a, i, floor, high, gaps in header["seen"]],
    )  # fmt: skip
    store = FrameStore(state.capacity, state.frame_stack)
    store.restore(state)
    extra = {k.removeprefix("extra."): v for k, v in arrays.items() if k.startswith("extra.")}
    tree, max_priority = extra.pop("tree", None), extra.pop("max_priority", None)
    sampler = SamplerState(tree, 1.0 if max_priority is None else float(max_priority[0]))
    return Snapshot(store, sampler, extra)
