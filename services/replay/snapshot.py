"""Replay snapshots: the whole store (and the sampler's priorities) in one file, no pickle.

What is saved is what :meth:`FrameStore.state` and :meth:`Sampler.state` return, and a store is
rebuilt with :meth:`FrameStore.restore`. Layout: ``MAGIC``, an 8-byte little-endian header
length, a JSON header (format version, the SHA-256 of the body, the name, dtype, shape and offset
of every array, and the store's scalars and stream maps), then the body: the raw arrays one after
another. Frame blobs are stored concatenated with their lengths; the sampler's tree and largest
priority, and the caller's own arrays, as ``extra.NAME``. Written to ``PATH.tmp`` and renamed, so
a crash leaves the previous snapshot. A file that fails any check raises :class:`SnapshotError`
and is left where it is. A file written before the store kept each transition's acting weights
version (no ``versions`` array) restores with every version unknown (-1).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from services.replay.sampler import Sampler, SamplerState
from services.replay.storage import RING_ARRAYS, FrameStore, StoreState

MAGIC = b"TFDSNAP\x01"
VERSION = 1
SAMPLER_ARRAYS = ("tree", "max_priority")  # stored as extra.tree, extra.max_priority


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


def _arrays(
    state: StoreState, sampler: SamplerState, extra: dict[str, npt.NDArray[Any]]
) -> dict[str, npt.NDArray[Any]]:
    """Every array of the body, by name, contiguous."""
    top, top_len = _blobs(state.top)
    fpv, fpv_len = _blobs(state.fpv)
    arrays: dict[str, npt.NDArray[Any]] = {name: getattr(state, name) for name in RING_ARRAYS}
    arrays |= {
        "top": top, "top_len": top_len, "fpv": fpv, "fpv_len": fpv_len,
        "count": np.asarray(state.count, dtype=np.int64),
        "free": np.asarray(state.free, dtype=np.int64),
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
    return {
        "version": VERSION,
        "arrays": specs,
        "capacity": state.capacity, "depth": state.frame_stack, "size": state.size,
        "inserted": state.inserted, "frame_bytes": state.frame_bytes,
        "windows": [[_key_to_json(k), v] for k, v in state.windows.items()],
        "last": [[_key_to_json(k), v] for k, v in state.last.items()],
        "streams": [[_key_to_json(k), list(v)] for k, v in state.streams.items()],
        "seen": [[a, floor, sorted(seen)] for a, (floor, seen) in state.seen.items()],
    }  # fmt: skip


def write(
    path: Path,
    store: FrameStore,
    sampler: Sampler | None = None,
    extra: dict[str, npt.NDArray[Any]] | None = None,
) -> int:
    """Write the state of ``store`` and ``sampler`` and the ``extra`` arrays (e.g. counters)
    atomically; returns the size in bytes.

    Raises:
        ValueError: an ``extra`` name is one of :data:`SAMPLER_ARRAYS`.
        OSError: the file cannot be written (the previous snapshot is kept).
    """
    state = store.state()
    sampler_state = sampler.state() if sampler is not None else SamplerState()
    arrays = _arrays(state, sampler_state, extra or {})
    header = _header(state, arrays)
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
    return len(MAGIC) + 8 + len(head) + sum(a.nbytes for a in arrays.values())


def read(path: Path, capacity: int | None = None, frame_stack: int | None = None) -> Snapshot:
    """Restore a store, the sampler's state and the extra arrays from ``path``; check everything
    first (``capacity`` and ``frame_stack``, when given, must be the snapshot's).

    Raises:
        SnapshotError: the file is missing, unreadable, damaged, of another format version, or of
            another capacity or frame stack; the message names the file and the problem.
    """
    try:
        header, arrays = _load(path, capacity, frame_stack)
        return _build(header, arrays)
    except SnapshotError:
        raise
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise SnapshotError(f"{path}: damaged snapshot ({exc.__class__.__name__}: {exc})") from exc


def _load(
    path: Path, capacity: int | None, frame_stack: int | None
) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """The checked header and the body's arrays by name."""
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
    if frame_stack is not None and header["depth"] != frame_stack:
        raise SnapshotError(
            f"{path}: snapshot frame stack {header['depth']} != configured {frame_stack}"
        )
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
    return header, arrays


def _build(header: dict[str, Any], arrays: dict[str, npt.NDArray[Any]]) -> Snapshot:
    """The store restored from its saved state, the sampler's state, the extra arrays."""
    state = StoreState(
        capacity=header["capacity"], frame_stack=header["depth"], size=header["size"],
        inserted=header["inserted"], frame_bytes=header["frame_bytes"],
        refs=arrays["refs"], actions=arrays["actions"], rewards=arrays["rewards"],
        terminal=arrays["terminal"], ids=arrays["ids"], next_ids=arrays["next_ids"],
        versions=arrays.get("versions", np.full(header["capacity"], -1, np.int32)),
        top=_split(arrays["top"], arrays["top_len"]), fpv=_split(arrays["fpv"], arrays["fpv_len"]),
        count=arrays["count"].tolist(), free=arrays["free"].tolist(),
        windows={_key_from_json(k): list(v) for k, v in header["windows"]},
        last={_key_from_json(k): int(v) for k, v in header["last"]},
        streams={_key_from_json(k): (v[0], v[1]) for k, v in header["streams"]},
        seen={int(a): (int(floor), set(seen)) for a, floor, seen in header["seen"]},
    )  # fmt: skip
    store = FrameStore(state.capacity, state.frame_stack)
    store.restore(state)
    extra = {k.removeprefix("extra."): v for k, v in arrays.items() if k.startswith("extra.")}
    tree, max_priority = extra.pop("tree", None), extra.pop("max_priority", None)
    sampler = SamplerState(tree, 1.0 if max_priority is None else float(max_priority[0]))
    return Snapshot(store, sampler, extra)
