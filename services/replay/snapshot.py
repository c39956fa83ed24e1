"""Replay snapshots: the whole store (and the sampler's priorities) in one file, no pickle.

Layout: ``MAGIC``, an 8-byte little-endian header length, a JSON header (format version, the
SHA-256 of the body, the name, dtype, shape and offset of every array, and the store's scalar
state), then the body: the raw arrays one after another. Frame blobs are stored concatenated with
their lengths. Written to ``PATH.tmp`` and renamed, so a crash leaves the previous snapshot.
A file that fails any check raises :class:`SnapshotError` and is left where it is.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.replay.storage import FrameStore

MAGIC = b"TFDSNAP\x01"
VERSION = 1


class SnapshotError(ValueError):
    """A snapshot that cannot be restored; the message names the file and the problem."""


def _key_to_json(key: Any) -> Any:
    return {"t": list(key)} if isinstance(key, tuple) else key


def _key_from_json(obj: Any) -> Any:
    return tuple(obj["t"]) if isinstance(obj, dict) else obj


def _blobs(blobs: list[bytes]) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]:
    lengths = np.fromiter((len(b) for b in blobs), dtype=np.int64, count=len(blobs))
    return np.frombuffer(b"".join(blobs), dtype=np.uint8), lengths


def _split(data: npt.NDArray[np.uint8], lengths: npt.NDArray[np.int64]) -> list[bytes]:
    raw = data.tobytes()
    ends = np.cumsum(lengths).tolist()
    starts = [0, *ends][: len(ends)]
    return [raw[a:b] for a, b in zip(starts, ends, strict=True)]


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


def write(path: Path, store: FrameStore, extra: dict[str, npt.NDArray[Any]] | None = None) -> int:
    """Write ``store`` and ``extra`` arrays (e.g. priorities) atomically; returns the size."""
    top, top_len = _blobs(store._top)
    fpv, fpv_len = _blobs(store._fpv)
    arrays: dict[str, npt.NDArray[Any]] = {
        "refs": store.refs, "actions": store.actions, "rewards": store.rewards,
        "terminal": store.terminal, "ids": store.ids, "next_ids": store.next_ids,
        "top": top, "top_len": top_len,
        "fpv": fpv, "fpv_len": fpv_len, "count": np.asarray(store._count, dtype=np.int64),
        "free": np.asarray(store._free, dtype=np.int64),
    }  # fmt: skip
    for name, value in (extra or {}).items():
        arrays[f"extra.{name}"] = value
    specs, offset = {}, 0
    for name, value in arrays.items():
        array = np.ascontiguousarray(value)
        arrays[name] = array
        specs[name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset}
        offset += array.nbytes
    header: dict[str, Any] = {
        "version": VERSION,
        "arrays": specs,
        "capacity": store.capacity, "depth": store.depth, "size": store.size,
        "inserted": store.inserted, "frame_bytes": store.frame_bytes,
        "windows": [[_key_to_json(k), v] for k, v in store._windows.items()],
        "last": [[_key_to_json(k), v] for k, v in store._last.items()],
        "streams": [[_key_to_json(k), list(v)] for k, v in store._streams.items()],
        "seen": [[a, floor, sorted(seen)] for a, (floor, seen) in store._seen.items()],
    }  # fmt: skip
    digest = _checksum(header)
    for array in arrays.values():
        digest.update(_bytes_of(array))
    header["sha256"] = digest.hexdigest()
    head = json.dumps(header).encode()
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        f.write(MAGIC + struct.pack("<Q", len(head)) + head)
        for array in arrays.values():
            f.write(_bytes_of(array))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return len(MAGIC) + 8 + len(head) + offset


def read(
    path: Path, capacity: int | None = None, depth: int | None = None
) -> tuple[FrameStore, dict[str, npt.NDArray[Any]]]:
    """Restore a store (and the extra arrays) from ``path``; check everything first."""
    try:
        return _read(path, capacity, depth)
    except SnapshotError:
        raise
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise SnapshotError(f"{path}: damaged snapshot ({exc.__class__.__name__}: {exc})") from exc


def _read(
    path: Path, capacity: int | None, depth: int | None
) -> tuple[FrameStore, dict[str, npt.NDArray[Any]]]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SnapshotError(f"{path}: cannot read snapshot ({exc.strerror})") from exc
    if raw[: len(MAGIC)] != MAGIC:
        raise SnapshotError(f"{path}: not a tfdueling replay snapshot (bad magic)")
    try:
        (length,) = struct.unpack_from("<Q", raw, len(MAGIC))
        start = len(MAGIC) + 8
        header = json.loads(raw[start : start + length])
    except (struct.error, ValueError) as exc:
        raise SnapshotError(f"{path}: damaged snapshot header ({exc})") from exc
    if header.get("version") != VERSION:
        raise SnapshotError(
            f"{path}: snapshot version {header.get('version')!r}, expected {VERSION}"
        )
    if capacity is not None and header["capacity"] != capacity:
        raise SnapshotError(
            f"{path}: snapshot capacity {header['capacity']} != configured {capacity}"
        )
    if depth is not None and header["depth"] != depth:
        raise SnapshotError(f"{path}: snapshot frame stack {header['depth']} != configured {depth}")
    body = memoryview(raw)[start + length :]
    if _checksum(header, body).hexdigest() != header.get("sha256"):
        raise SnapshotError(f"{path}: checksum mismatch: the snapshot is corrupt")
    arrays = {}
    for name, spec in header["arrays"].items():
        dtype = np.dtype(spec["dtype"])
        count = int(np.prod(spec["shape"])) if spec["shape"] else 1
        arrays[name] = (
            np.frombuffer(body, dtype, count, spec["offset"]).reshape(spec["shape"]).copy()
        )
    store = FrameStore(header["capacity"], header["depth"])
    store.refs, store.actions, store.rewards = arrays["refs"], arrays["actions"], arrays["rewards"]
    store.terminal, store.ids, store.next_ids = (
        arrays["terminal"],
        arrays["ids"],
        arrays["next_ids"],
    )
    store.size, store.inserted, store.frame_bytes = (
        header["size"],
        header["inserted"],
        header["frame_bytes"],
    )
    store._top = _split(arrays["top"], arrays["top_len"])
    store._fpv = _split(arrays["fpv"], arrays["fpv_len"])
    store._count = arrays["count"].tolist()
    store._free = arrays["free"].tolist()
    store._windows = {_key_from_json(k): list(v) for k, v in header["windows"]}
    store._last = {_key_from_json(k): int(v) for k, v in header["last"]}
    store._streams = {_key_from_json(k): (v[0], v[1]) for k, v in header["streams"]}
    store._seen = {int(a): (int(floor), set(seen)) for a, floor, seen in header["seen"]}
    extra = {k.removeprefix("extra."): v for k, v in arrays.items() if k.startswith("extra.")}
    return store, extra
