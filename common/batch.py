"""Mini-batches: the tensors the learner trains on, decoded from a :class:`common.wire.Sample` (a
sample as the replay holds it: compressed frames, index arrays). Decoding is the only place
frames are decompressed; each unique frame is decoded once and the stacks of ``s`` and ``s'``
are gathered from the decoded frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from common.codec import Codec, decompress_into
from common.wire import Sample

if TYPE_CHECKING:  # torch is imported where tensors are made: the bus, the replay service and
    import torch  # the viewer pass samples along and stay ~300 MB smaller without it


@dataclass(frozen=True)
class Batch:
    """Tensors of one update; frames stay uint8 until the network scales them. ``versions`` is
    bookkeeping, not an input of the update: a numpy array that stays on the host."""

    top: torch.Tensor  # [B, 4, 64, 64] uint8, s
    fpv: torch.Tensor  # [B, 4, 64, 64] uint8, s
    next_top: torch.Tensor  # [B, 4, 64, 64] uint8, s'
    next_fpv: torch.Tensor  # [B, 4, 64, 64] uint8, s'
    actions: torch.Tensor  # [B] int64
    rewards: torch.Tensor  # [B] float32
    discounts: torch.Tensor  # [B] float32: gamma ** n, or 0 after a terminal step
    ids: torch.Tensor  # [B] int64
    weights: torch.Tensor  # [B] float32, ones for uniform sampling
    versions: npt.NDArray[np.int32]  # [B] weights version that acted in each row, -1 unknown

    def to(self, device: str | torch.device) -> Batch:
        """The batch on ``device``; asynchronous only towards a GPU (a copy to the host that
        did not wait could be read before it landed)."""
        ahead = str(device).split(":")[0] != "cpu"  # (torch is not imported here)
        move = {
            k: v.to(device, non_blocking=ahead) for k, v in self.__dict__.items() if k != "versions"
        }
        return Batch(**move, versions=self.versions)


def decode_frames(blobs: list[bytes], px: int, codec: Codec) -> npt.NDArray[np.uint8]:
    """``[U, px, px]`` uint8 from ``U`` compressed frames."""
    frames = np.empty((len(blobs), px, px), dtype=np.uint8)
    for k, blob in enumerate(blobs):
        decompress_into(blob, frames[k], codec)
    return frames


def to_batch(sample: Sample, gamma: float, px: int, codec: Codec) -> Batch:
    """Decompress each unique frame once and gather the stacks of ``s`` and ``s'``."""
    import torch

    top = decode_frames(sample.top, px, codec)  # [U, px, px]
    fpv = decode_frames(sample.fpv, px, codec)
    s, s_next = sample.state_index()  # [B, frame_stack] each
    rows = len(sample.ids)
    weights = sample.weights if sample.weights is not None else np.ones(rows, np.float32)
    versions = sample.versions if sample.versions is not None else np.full(rows, -1, np.int32)
    if sample.discounts is not None:
        discounts = sample.discounts.astype(np.float32)
    else:
        discounts = np.where(sample.terminal, 0.0, gamma).astype(np.float32)
    return Batch(
        top=torch.from_numpy(top[s]),
        fpv=torch.from_numpy(fpv[s]),
        next_top=torch.from_numpy(top[s_next]),
        next_fpv=torch.from_numpy(fpv[s_next]),
        actions=torch.from_numpy(sample.actions.astype(np.int64)),
        rewards=torch.from_numpy(sample.rewards.astype(np.float32)),
        discounts=torch.from_numpy(discounts),
        ids=torch.from_numpy(sample.ids.astype(np.int64)),
        weights=torch.from_numpy(weights.astype(np.float32)),
        versions=versions.astype(np.int32),
    )


def split(batch: Batch, rows: int) -> list[Batch]:
    """Cut a decoded batch into consecutive batches of ``rows`` (the last may be smaller)."""
    total = len(batch.ids)
    return [
        Batch(**{k: v[start : start + rows] for k, v in batch.__dict__.items()})
        for start in range(0, total, rows)
    ]
