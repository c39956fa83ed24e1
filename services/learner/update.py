"""The learner's state and its update (docs/paper.md §4-5): online and target nets, Adam, sync.

Example::

    learner = Learner(config.learner)
    result = learner.update(batch)       # one gradient step on a decoded mini-batch
"""

from __future__ import annotations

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


def sync_target(online: QNetwork, target: QNetwork) -> None:
    """Copy the online weights into the target network (every ``target_sync_updates``)."""
    target.load_state_dict(online.state_dict())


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

    def update(self, batch: Batch) -> UpdateResult:
        """One gradient step; syncs the target network every ``target_sync_updates``."""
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
        if self.cfg.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.max_grad_norm)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.cfg.target_sync_updates == 0:
            sync_target(self.online, self.target)
        return UpdateResult(
            float(loss.detach()), float(q_sa.detach().mean()), td_error.cpu().numpy()
        )

    def _autocast(self) -> torch.autocast:
        enabled = self.cfg.precision == "bf16"
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=enabled)
