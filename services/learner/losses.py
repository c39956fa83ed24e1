"""Targets and losses of SPEC §5 as small pure functions, named like the maths.

``discount`` is the bootstrap factor of each row: ``gamma ** n`` when the n-step window ends in a
state to bootstrap from (a truncation included), ``0`` when it ends in a terminal state.

- DQN with a target network (eq. 2): ``y = r + discount * max_a q_target(s', a)``
- double DQN (eq. 3 and 5): ``y = r + discount * q_target(s', argmax_a q_online(s', a))``
- TD loss: ``w * (y - q(s, a))**2`` (the paper) or ``w * huber(y - q(s, a))``, averaged.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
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


def n_step_returns(
    rewards: npt.NDArray[np.floating],
    terminated: npt.NDArray[np.bool_],
    gamma: float,
    n: int,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """n-step returns over one episode's steps ``0..T-1``.

    Row ``t``: ``G_t = sum_k gamma**k r[t+k]`` over ``k < m``, where the window of ``m <= n`` steps
    stops early at a terminal step or at the episode's last step; the bootstrap ``discount`` is
    ``gamma**m``, or 0 if the window ends on a terminal step; ``next_index`` is ``t + m``, the
    observation to bootstrap from. A truncated episode simply ends without a terminal flag, so its
    last rows still bootstrap from the final observation.
    """
    steps = len(rewards)
    t = np.arange(steps)
    returns = np.zeros(steps)
    length = np.zeros(steps, dtype=np.int64)  # m, the window of each row
    open_ = np.ones(steps, dtype=bool)  # the window of row t still takes steps
    for k in range(n):  # vectorised over rows; n is small
        idx = t + k
        take = open_ & (idx < steps)
        returns[take] += gamma**k * rewards[idx[take]]
        length[take] += 1
        open_ = take & ~terminated[np.minimum(idx, steps - 1)]
    last = t + length - 1
    discounts = np.where(terminated[last], 0.0, np.power(gamma, length.astype(np.float64)))
    return returns, discounts, t + length
