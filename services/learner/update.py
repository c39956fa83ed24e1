"""The learner's state and its update (docs/paper.md §4-5): online and target nets, Adam, sync.

An update whose loss or gradient norm is not finite (a NaN reward from a damaged sample, an
overflow) is skipped: its gradients are dropped before Adam sees them, so the weights, Adam's
moments, the update count and the target sync stay as they were, and the caller neither
publishes, checkpoints nor sends priorities for it (:attr:`UpdateResult.applied`). One host sync
per update brings the loss, the mean Q, the gradient norm and the TD errors back together. After
``learner.max_bad_updates`` skipped updates in a row, :meth:`Learner.update` raises
:class:`BadUpdatesError`; the learner service and the local trainer then stop without writing a
checkpoint, so the last good one stays.

Example::

    learner = Learner(config.learner)
    result = learner.update(batch)       # one gradient step on a decoded mini-batch
    if result.applied:
        ...                              # priorities, publication, logging
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from common.batch import Batch
from common.config import LearnerConfig
from common.model import QNetwork, build_network
from services.learner.losses import double_dqn_target, dqn_target, q_taken, td_loss


@dataclass(frozen=True)
class UpdateResult:
    loss: float
    mean_q: float
    td_error: npt.NDArray[np.float32]  # [B], for priority updates
    applied: bool = True  # False: a non-finite loss or gradient, the step was not taken


class BadUpdatesError(RuntimeError):
    """``learner.max_bad_updates`` updates in a row had a non-finite loss or gradient."""


def sync_target(online: QNetwork, target: QNetwork) -> None:
    """Copy the online weights into the target network (every ``target_sync_updates``)."""
    target.load_state_dict(online.state_dict())


def stop_message(exc: BadUpdatesError, checkpoint: object, exists: bool) -> str:
    """What the learner service and the local trainer say as they stop on ``exc``."""
    if exists:
        return f"{exc}; stopping without a checkpoint: the last good one, {checkpoint}, is kept"
    return f"{exc}; stopping without a checkpoint (none was written yet, {checkpoint})"


class Learner:
    """Networks, optimiser and counters of one learner."""

    def __init__(self, cfg: LearnerConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        torch.manual_seed(seed)
        self.online = build_network(
            cfg.variant, self.device, cfg.channels_last and self.device.type == "cpu"
        )
        self.target = build_network(
            cfg.variant, self.device, cfg.channels_last and self.device.type == "cpu"
        )
        sync_target(self.online, self.target)
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.learning_rate)
        self.updates = 0
        self.skipped_updates = 0  # by this process: a non-finite loss or gradient
        self.bad_streak = 0  # skipped updates since the last applied one

    def update(self, batch: Batch) -> UpdateResult:
        """One gradient step; syncs the target network every ``target_sync_updates``. A
        non-finite loss or gradient norm skips the step (``applied`` False, nothing changed
        but :attr:`skipped_updates` and :attr:`bad_streak`).

        Raises:
            BadUpdatesError: this was the ``max_bad_updates``-th skipped update in a row.
        """
        dev = self.device
        net = self.online
        top, fpv = net.prepare(batch.top), net.prepare(batch.fpv)
        next_top, next_fpv = net.prepare(batch.next_top), net.prepare(batch.next_fpv)
        rewards, discounts = batch.rewards.to(dev), batch.discounts.to(dev)
        with self._autocast():
            q = self.online(top, fpv).float()  # [B, 3]
            with torch.no_grad():
                q_target_next = self.target(next_top, next_fpv).float()  # [B, 3]
                q_online_next = (
                    self.online(next_top, next_fpv).float() if self.online.spec.double_q else None
                )  # [B, 3]
        q_sa = q_taken(q, batch.actions.to(dev))  # [B]
        if q_online_next is not None:
            y = double_dqn_target(rewards, discounts, q_online_next, q_target_next)
        else:
            y = dqn_target(rewards, discounts, q_target_next)
        loss, td_error = td_loss(q_sa, y, self.cfg.loss, batch.weights.to(dev))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        if self.cfg.max_grad_norm > 0:  # the norm before clipping
            norm = torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.max_grad_norm)
        else:
            grads = [p.grad for p in self.online.parameters() if p.grad is not None]
            norm = torch.nn.utils.get_total_norm(grads)
        head = torch.stack([loss.detach(), q_sa.detach().mean(), norm.detach()]).float()
        host = torch.cat([head, td_error.float()]).cpu().numpy()  # the one host sync
        loss_v, mean_q, norm_v = (float(v) for v in host[:3])
        td = host[3:]
        if not (math.isfinite(loss_v) and math.isfinite(norm_v)):
            return self._skip(loss_v, mean_q, td)
        self.optimizer.step()
        self.bad_streak = 0
        self.updates += 1
        if self.updates % self.cfg.target_sync_updates == 0:
            sync_target(self.online, self.target)
        return UpdateResult(loss_v, mean_q, td)

    def _skip(self, loss: float, mean_q: float, td: npt.NDArray[np.float32]) -> UpdateResult:
        """Drop the gradients of a non-finite update; raise after too many in a row."""
        self.optimizer.zero_grad(set_to_none=True)
        self.skipped_updates += 1
        self.bad_streak += 1
        limit = self.cfg.max_bad_updates
        if self.bad_streak >= limit:
            raise BadUpdatesError(
                f"{self.bad_streak} updates in a row had a non-finite loss or gradient (loss "
                f"{loss}) and were skipped, the limit learner.max_bad_updates = {limit}: the "
                f"samples or the weights are damaged; the weights are those of update "
                f"{self.updates}"
            )
        return UpdateResult(loss, mean_q, td, applied=False)

    def _autocast(self) -> torch.autocast:
        enabled = self.cfg.precision == "bf16"
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=enabled)
