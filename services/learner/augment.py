"""Random-shift augmentation of training frames (``learner.augment = "shift"``; DrQ, Kostrikov
et al. 2020): each stacked state is padded by ``pad`` pixels on every side with copies of its
edge pixels and cropped back to its size at a random offset.

The rules, and why:

- one offset per row and per stream, the same for every frame of the stack: the network reads
  motion from the differences between stacked frames, and shifting them apart would invent it;
- a different offset for each row of the batch, and for the top view and the first-person view
  of a row: the network is to see many shifted copies of a scene, not one;
- offsets drawn independently for ``s`` and ``s'``: DrQ's setting, where the target of a row is
  the value of its next state seen at another shift;
- training only: the learner's update calls it on a sampled batch; an actor's policy and the
  test protocol act on the frames as rendered.

Padding with edge pixels and cropping at offset ``(dy, dx)`` in ``[0, 2 pad]`` is the same as
reading pixel ``clamp(i + dy - pad, 0, side - 1)`` of the original: one gather of uint8 frames,
no padded copy, on whatever device the frames are.
"""

from __future__ import annotations

import torch


def draw_offsets(rows: int, pad: int, generator: torch.Generator) -> torch.Tensor:
    """``[rows, 2]`` int64 offsets (dy, dx), each uniform in ``-pad .. pad``."""
    return torch.randint(-pad, pad + 1, (rows, 2), generator=generator)


def shift(frames: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """``frames`` ``[B, S, H, W]`` with row ``b``'s whole stack moved by ``offsets[b]``
    (``[B, 2]``: rows down, columns right), the edge pixels repeated into what it uncovers:
    ``out[b, :, i, j] = frames[b, :, clamp(i + dy, 0, H - 1), clamp(j + dx, 0, W - 1)]``."""
    b, s, h, w = frames.shape
    dev = frames.device
    offsets = offsets.to(dev)
    rows = (torch.arange(h, device=dev) + offsets[:, :1]).clamp_(0, h - 1)  # [B, H]
    cols = (torch.arange(w, device=dev) + offsets[:, 1:]).clamp_(0, w - 1)  # [B, W]
    batch = torch.arange(b, device=dev)[:, None, None, None]
    stack = torch.arange(s, device=dev)[None, :, None, None]
    return frames[batch, stack, rows[:, None, :, None], cols[:, None, None, :]]


def random_shift(frames: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """``frames`` ``[B, S, H, W]``, each row's stack shifted by its own random offset of at most
    ``pad`` pixels each way (:func:`shift`)."""
    return shift(frames, draw_offsets(frames.shape[0], pad, generator))
