"""The learner's state and its update (docs/paper.md §4-5): online and target nets, Adam, sync.

An update whose loss or gradient norm is not finite (a NaN reward from a damaged sample, an
overflow) is skipped: its gradients are dropped before Adam sees them, so the weights, Adam's
moments, the update count and the target sync stay as they were, and the caller neither
publishes, checkpoints nor sends priorities for it (:attr:`UpdateResult.applied`). One host sync
per update brings the loss, the mean Q, the gradient norm and the TD errors back together. After
``learner.max_bad_updates`` skipped updates in a row, :meth:`Learner.update` raises
:class:`BadUpdatesError`; the learner service and the local trainer then stop without writing a
checkpoint, so the last good one stays.

Three knobs of data-efficient value learning, each off by default (the paper's algorithm):
``learner.augment`` shifts the sampled frames (:mod:`services.learner.augment`; the update
only, never acting), ``learner.target_tau`` makes the target a Polyak average of the online
network instead of a copy every ``target_sync_updates``, and ``learner.reset_every_updates``
shrinks and perturbs the online network towards a fresh initialisation (:func:`shrink_perturb`).

Example::

    learner = Learner(config.learner)
    result = learner.update(batch)       # one gradient step on a decoded mini-batch
    if result.applied:
        ...                              # priorities, publication, logging
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import torch

from common.batch import Batch
from common.config import LearnerConfig
from common.model import QNetwork, build_network
from common.precision import Choice, candidates_on, choose, time_calls, torch_device
from services.learner.augment import random_shift
from services.learner.losses import double_dqn_target, dqn_target, q_taken, td_loss


@dataclass(frozen=True)
class UpdateResult:
    loss: float
    mean_q: float
    td_error: npt.NDArray[np.float32]  # [B], for priority updates
    applied: bool = True  # False: a non-finite loss or gradient, the step was not taken


LOG_EVERY = (
    100  # applied updates per learner.jsonl row, in the learner service and the local trainer
)


@dataclass
class LossWindow:
    """The loss and mean Q of the applied updates since the last ``learner.jsonl`` row."""

    every: int = LOG_EVERY
    losses: list[float] = field(default_factory=list)
    mean_qs: list[float] = field(default_factory=list)

    def add(self, result: UpdateResult) -> None:
        self.losses.append(result.loss)
        self.mean_qs.append(result.mean_q)

    @property
    def due(self) -> bool:
        """Whether a row is due: ``every`` updates since the last."""
        return len(self.losses) >= self.every

    def take(self) -> tuple[float, float]:
        """The window's mean loss and mean Q; the window starts anew."""
        means = float(np.mean(self.losses)), float(np.mean(self.mean_qs))
        self.losses.clear()
        self.mean_qs.clear()
        return means


@dataclass
class WindowRate:
    """Updates/s between successive readings: each :meth:`read` gives the rate since the one
    before (the first: since ``at``); both trainers' ``learner.jsonl`` rows carry it."""

    at: float  # time.monotonic() of the last reading
    updates: int  # the update count at it

    def read(self, updates: int, now: float) -> float:
        rate = (updates - self.updates) / max(now - self.at, 1e-9)
        self.at, self.updates = now, updates
        return rate


def train_step(
    learner: Learner,
    batch: Batch,
    window: LossWindow,
    set_priorities: Callable[[npt.NDArray[np.float32]], None] | None = None,
) -> UpdateResult | None:
    """One update of the training loop, the same for the learner service and the local trainer:
    the gradient step, then for an applied one its TD errors as the sampled rows' new priorities
    (``set_priorities``, where the replay is prioritised) and its loss and mean Q into
    ``window``. None for a skipped update (a non-finite loss or gradient: its TD errors must not
    become priorities).

    Raises:
        BadUpdatesError: ``learner.max_bad_updates`` updates in a row were skipped.
    """
    result = learner.update(batch)
    if not result.applied:
        return None
    if set_priorities is not None:
        set_priorities(result.td_error)
    window.add(result)
    return result


class BadUpdatesError(RuntimeError):
    """``learner.max_bad_updates`` updates in a row had a non-finite loss or gradient."""


def sync_target(online: QNetwork, target: QNetwork) -> None:
    """Copy the online weights into the target network (every ``target_sync_updates``)."""
    target.load_state_dict(online.state_dict())


@torch.no_grad()
def soft_update(online: QNetwork, target: QNetwork, tau: float) -> None:
    """Polyak averaging, ``target <- target + tau * (online - target)`` for every parameter
    (``learner.target_tau``): the target trails the online network smoothly instead of jumping
    every ``target_sync_updates``."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


@torch.no_grad()
def shrink_perturb(net: QNetwork, fresh: QNetwork, shrink: float) -> None:
    """``net <- shrink * net + (1 - shrink) * fresh`` for every parameter (Ash & Adams 2020;
    BBF's resets): the weights move part of the way back to a new initialisation, which keeps
    what they learned in a scaled-down form and restores the plasticity that many updates on
    few data take away."""
    torch._foreach_lerp_(list(net.parameters()), list(fresh.parameters()), 1.0 - shrink)


def stop_message(exc: BadUpdatesError, checkpoint: object, exists: bool) -> str:
    """What the learner service and the local trainer say as they stop on ``exc``."""
    if exists:
        return f"{exc}; stopping without a checkpoint: the last good one, {checkpoint}, is kept"
    return f"{exc}; stopping without a checkpoint (none was written yet, {checkpoint})"


log = logging.getLogger("tfd.learner")
TIMING_S = 0.25  # each candidate precision, each round, at start (learner.precision = "auto")


def synthetic_batch(batch: int, px: int = 64, frame_stack: int = 4, seed: int = 0) -> Batch:
    """A mini-batch of random frames and rewards: for timing, never for training."""
    g = torch.Generator().manual_seed(seed)

    def frames() -> torch.Tensor:
        return torch.randint(0, 256, (batch, frame_stack, px, px), dtype=torch.uint8, generator=g)

    return Batch(
        frames(), frames(), frames(), frames(),
        actions=torch.randint(0, 3, (batch,), generator=g),
        rewards=torch.randn(batch, generator=g),
        discounts=torch.full((batch,), 0.99),
        ids=torch.arange(batch),
        weights=torch.ones(batch),
        versions=np.full(batch, -1, np.int32),
    )  # fmt: skip


def choose_precision(cfg: LearnerConfig, device: torch.device) -> Choice:
    """``learner.precision = "auto"``: time updates of each candidate precision on ``device``
    (throwaway networks, a random batch of ``batch_size``) and keep the faster."""
    trials: dict[str, Learner] = {}
    batch = synthetic_batch(cfg.batch_size).to(device)

    def timer(precision: str) -> float:
        if precision not in trials:
            trials[precision] = Learner(dataclasses.replace(cfg, precision=precision))  # type: ignore[arg-type]
        trial = trials[precision]
        return time_calls(lambda: trial.update(batch), 1, TIMING_S, device)

    key = ("learner", cfg.variant, cfg.batch_size, str(device), cfg.channels_last,
           torch.get_num_threads())  # fmt: skip
    return choose(key, timer, candidates_on(device))


def make_optimizer(net: QNetwork, learning_rate: float) -> torch.optim.Adam:
    """Adam over ``net``'s parameters, fused (one kernel over all of them, on the CPU as on a GPU)
    where this PyTorch build has it for the device, else its multi-tensor form: ``tfd bench
    learner`` measured fused Adam faster on the CPU (docs/architecture.md, "Learning")."""
    params = list(net.parameters())
    try:
        return torch.optim.Adam(params, lr=learning_rate, fused=True)
    except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device or build
        return torch.optim.Adam(params, lr=learning_rate)


class Learner:
    """Networks, optimiser and counters of one learner. With ``precision = "auto"`` the
    precision is chosen by :func:`choose_precision` (:attr:`precision` says which, and what
    each measured)."""

    def __init__(self, cfg: LearnerConfig, seed: int = 0) -> None:
        self.device = torch_device(cfg.device, "learner.device")
        if cfg.precision == "auto":
            self.precision = choose_precision(cfg, self.device)
            log.info("learner precision %s", self.precision.describe())
            cfg = dataclasses.replace(cfg, precision=self.precision.precision)  # type: ignore[arg-type]
        else:
            self.precision = Choice(cfg.precision)
        self.cfg = cfg
        self.seed = seed
        torch.manual_seed(seed)
        self._channels_last = cfg.channels_last and self.device.type == "cpu"
        self.online = build_network(cfg.variant, self.device, self._channels_last)
        self.target = build_network(cfg.variant, self.device, self._channels_last)
        self._augment_rng = torch.Generator().manual_seed(seed)  # the shifts' draws
        sync_target(self.online, self.target)
        self.target.requires_grad_(False)
        self.optimizer = make_optimizer(self.online, cfg.learning_rate)
        self.updates = 0
        self.skipped_updates = 0  # by this process: a non-finite loss or gradient
        self.bad_streak = 0  # skipped updates since the last applied one

    def update(self, batch: Batch) -> UpdateResult:
        """One gradient step, then the target's update and any reset (:meth:`_after_step`). A
        non-finite loss or gradient norm skips the step (``applied`` False, nothing changed
        but :attr:`skipped_updates` and :attr:`bad_streak`).

        Raises:
            BadUpdatesError: this was the ``max_bad_updates``-th skipped update in a row.
        """
        dev = self.device
        net = self.online
        top, fpv, next_top, next_fpv = (
            net.prepare(self._augment(x))
            for x in (batch.top, batch.fpv, batch.next_top, batch.next_fpv)
        )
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
        self._after_step()
        return UpdateResult(loss_v, mean_q, td)

    def _augment(self, frames: torch.Tensor) -> torch.Tensor:
        """A stack of the batch as the update sees it: randomly shifted with ``augment =
        "shift"`` (each call draws its own offsets), else as sampled."""
        if self.cfg.augment == "off":
            return frames
        return random_shift(frames, self.cfg.augment_pad_px, self._augment_rng)

    def _after_step(self) -> None:
        """The target's update (soft every step with ``target_tau`` > 0, else a copy every
        ``target_sync_updates``) and, every ``reset_every_updates``, a shrink-and-perturb."""
        cfg = self.cfg
        if cfg.target_tau > 0:
            soft_update(self.online, self.target, cfg.target_tau)
        elif self.updates % cfg.target_sync_updates == 0:
            sync_target(self.online, self.target)
        if cfg.reset_every_updates and self.updates % cfg.reset_every_updates == 0:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed + self.updates)  # a reset's draw: seed and update
                fresh = build_network(cfg.variant, self.device, self._channels_last)
            shrink_perturb(self.online, fresh, cfg.reset_shrink)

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
