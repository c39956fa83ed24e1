"""Frame codecs: every frame is compressed once, by whoever rendered it, and decompressed only by
the learner side. Frames are grayscale uint8 ``[64, 64]`` (4,096 bytes raw).

``zstd`` makes the smaller blobs, ``lz4`` the faster ones (``tfd bench replay`` measures both on
real frames; docs/benchmarks.md). The replay's memory per transition is what bounds its
capacity, so ``replay.codec`` defaults to zstd. Every call names its codec, the run's
``replay.codec``: a blob does not say which one made it.
"""

from __future__ import annotations

import threading
from typing import Literal

import lz4.block
import numpy as np
import numpy.typing as npt
import zstandard

Codec = Literal["lz4", "zstd"]
CODECS: tuple[Codec, ...] = ("lz4", "zstd")
ZSTD_LEVEL = 3
_local = threading.local()  # zstandard's (de)compressor objects are not thread-safe


def _zstd_c() -> zstandard.ZstdCompressor:
    if not hasattr(_local, "c"):
        _local.c = zstandard.ZstdCompressor(
            level=ZSTD_LEVEL, write_content_size=False, write_checksum=False
        )
    return _local.c  # type: ignore[no-any-return]


def _zstd_d() -> zstandard.ZstdDecompressor:
    if not hasattr(_local, "d"):
        _local.d = zstandard.ZstdDecompressor()
    return _local.d  # type: ignore[no-any-return]


class CodecError(ValueError):
    """A blob that does not decode to a frame of the expected size."""


def compress(frame: npt.NDArray[np.uint8], codec: Codec) -> bytes:
    raw = np.ascontiguousarray(frame, dtype=np.uint8).tobytes()
    if codec == "lz4":
        return bytes(lz4.block.compress(raw, store_size=False))
    if codec == "zstd":
        return _zstd_c().compress(raw)
    raise CodecError(f"unknown codec {codec!r}; choose one of {', '.join(CODECS)}")


def decompress_into(blob: bytes, out: npt.NDArray[np.uint8], codec: Codec) -> None:
    """Decode ``blob`` into the preallocated frame ``out`` (its size is the expected size)."""
    size = out.nbytes
    try:
        if codec == "lz4":
            raw = lz4.block.decompress(blob, uncompressed_size=size)
        elif codec == "zstd":
            raw = _zstd_d().decompress(blob, max_output_size=size)
        else:
            raise CodecError(f"unknown codec {codec!r}; choose one of {', '.join(CODECS)}")
    except (lz4.block.LZ4BlockError, zstandard.ZstdError) as exc:
        raise CodecError(f"corrupt {codec} frame: {exc}") from exc
    if len(raw) != size:
        raise CodecError(f"{codec} frame decodes to {len(raw)} bytes, expected {size}")
    out.reshape(-1)[:] = np.frombuffer(raw, dtype=np.uint8)


def decompress(
    blob: bytes, shape: tuple[int, int] = (64, 64), *, codec: Codec
) -> npt.NDArray[np.uint8]:
    out = np.empty(shape, dtype=np.uint8)
    decompress_into(blob, out, codec)
    return out
