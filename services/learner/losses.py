"""Targets (docs/paper.md §4) and losses (§5) as small pure functions, named like the maths.

``discount`` is the bootstrap factor of each row: ``gamma ** n`` when the n-step window ends in a
state to bootstrap from (a truncation included), ``0`` when it ends in a terminal state.

- DQN with a target network (eq. 2): ``y = r + discount * max_a q_target(s', a)``
- double DQN (eq. 3 and 5): ``y = r + discount * q_target(s', argmax_a q_online(s', a))``
- TD loss: ``w * (y - q(s, a))**2`` (the paper) or ``w * huber(y - q(s, a))``, averaged.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch alias

LossKind = Literal["squared", "huber"]


def dqn_target(
    r: torch.Tensor, discount: torch.Tensor, q_target_next: torch.Tensor
) -> torch.Tensor:
    """eq. 2: ``[B]``, ``[B]``, ``[B, A]`` -> ``[B]``."""
    return r + discount * q_target_next.max(dim=1).values


def double_dqn_target(
    r: torch.Tensor,
    discount: torch.Tensor,
    q_online_next: torch.Tensor,
    q_target_next: torch.Tensor,
) -> torch.Tensor:
    """eq. 3/5: the online net picks the action, the target net values it. ``[B]``."""
    a_star = q_online_next.argmax(dim=1, keepdim=True)  # [B, 1]
    return r + discount * q_target_next.gather(1, a_star).squeeze(1)


def q_taken(q: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``q(s, a)`` of the actions taken: ``[B, A]``, ``[B]`` int64 -> ``[B]``."""
    return q.gather(1, actions.long().unsqueeze(1)).squeeze(1)


def td_loss(
    q_sa: torch.Tensor,
    y: torch.Tensor,
    kind: LossKind = "squared",
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean TD loss and the TD errors ``y - q_sa`` (detached, for priorities)."""
    td_error = y.detach() - q_sa  # [B]
    if kind == "squared":
        per_row = td_error.pow(2)
    elif kind == "huber":
        per_row = F.huber_loss(q_sa, y.detach(), reduction="none", delta=1.0)
    else:
        raise ValueError(f"unknown loss {kind!r}: 'squared' or 'huber'")
    if weights is not None:
        per_row = per_row * weights
    return per_row.mean(), td_error.detach()
