"""Targets and losses against plain per-row loops on hand-made numbers.

``n_step_returns`` is the reference the replay's n-step samples are checked against
(``tests/test_replay_core.py``); it is itself checked against a plain loop here.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
import torch

from services.learner.losses import double_dqn_target, dqn_target, q_taken, td_loss

R = torch.tensor([1.0, -3.0, 0.5])
DISCOUNT = torch.tensor([0.99, 0.0, 0.99])  # row 1 ends in a terminal state
Q_ONLINE_NEXT = torch.tensor([[1.0, 5.0, 2.0], [0.0, 1.0, 9.0], [4.0, 3.0, 2.0]])
Q_TARGET_NEXT = torch.tensor([[7.0, 2.0, 3.0], [1.0, 1.0, 1.0], [0.5, 6.0, 1.0]])


def test_dqn_target_against_a_loop() -> None:
    y = dqn_target(R, DISCOUNT, Q_TARGET_NEXT)
    expected = [float(R[i] + DISCOUNT[i] * max(Q_TARGET_NEXT[i].tolist())) for i in range(3)]
    assert y.tolist() == pytest.approx(expected)
    assert y.tolist() == pytest.approx([1 + 0.99 * 7, -3.0, 0.5 + 0.99 * 6])


def test_double_dqn_target_uses_online_argmax_and_target_value() -> None:
    y = double_dqn_target(R, DISCOUNT, Q_ONLINE_NEXT, Q_TARGET_NEXT)
    expected = []
    for i in range(3):
        a_star = int(np.argmax(Q_ONLINE_NEXT[i].numpy()))
        expected.append(float(R[i] + DISCOUNT[i] * Q_TARGET_NEXT[i, a_star]))
    assert y.tolist() == pytest.approx(expected)
    # online picks 1 and 0, the target values those: 2 and 0.5, not its own maxima 7 and 6
    assert y.tolist() == pytest.approx([1 + 0.99 * 2, -3.0, 0.5 + 0.99 * 0.5])


def test_q_taken() -> None:
    q = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert q_taken(q, torch.tensor([2, 0])).tolist() == [3.0, 4.0]


def test_squared_and_huber_losses_with_weights() -> None:
    q = torch.tensor([1.0, 2.0, 0.0], requires_grad=True)
    y = torch.tensor([1.5, -1.0, 0.0])
    w = torch.tensor([1.0, 0.5, 2.0])
    loss, td = td_loss(q, y, "squared", w)
    deltas = [0.5, -3.0, 0.0]
    assert td.tolist() == pytest.approx(deltas)
    assert loss.item() == pytest.approx(
        sum(wi * d * d for wi, d in zip([1, 0.5, 2], deltas, strict=True)) / 3
    )
    loss, _ = td_loss(q, y, "huber", w)
    huber = [0.5 * d * d if abs(d) <= 1 else abs(d) - 0.5 for d in deltas]
    assert loss.item() == pytest.approx(
        sum(wi * h for wi, h in zip([1, 0.5, 2], huber, strict=True)) / 3
    )
    loss.backward()  # type: ignore[no-untyped-call]
    assert q.grad is not None
    with pytest.raises(ValueError, match="unknown loss"):
        td_loss(q, y, "l1")  # type: ignore[arg-type]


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


def plain_n_step(rewards: list[float], terminated: list[bool], gamma: float, n: int):  # type: ignore[no-untyped-def]
    out = []
    for t in range(len(rewards)):
        g, m, ended = 0.0, 0, False
        for k in range(n):
            if t + k >= len(rewards):
                break
            g += gamma**k * rewards[t + k]
            m += 1
            if terminated[t + k]:
                ended = True
                break
        out.append((g, 0.0 if ended else gamma**m, t + m))
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_n_step_returns_against_a_loop(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    steps = 12
    rewards = rng.normal(size=steps)
    terminated = np.zeros(steps, dtype=bool)
    terminated[-1] = seed != 0  # seed 0: a truncated episode, it bootstraps at the end
    returns, discounts, nxt = n_step_returns(rewards, terminated, 0.9, n)
    expected = plain_n_step(rewards.tolist(), terminated.tolist(), 0.9, n)
    assert returns.tolist() == pytest.approx([e[0] for e in expected])
    assert discounts.tolist() == pytest.approx([e[1] for e in expected])
    assert nxt.tolist() == [e[2] for e in expected]
    assert (discounts[-1] == 0.0) == bool(terminated[-1])


def test_one_step_returns_are_the_rewards() -> None:
    rewards = np.array([1.0, 2.0, 3.0])
    terminated = np.array([False, False, True])
    returns, discounts, nxt = n_step_returns(rewards, terminated, 0.99, 1)
    assert returns.tolist() == [1.0, 2.0, 3.0]
    assert discounts.tolist() == pytest.approx([0.99, 0.99, 0.0])
    assert nxt.tolist() == [1, 2, 3]
    returns, discounts, _ = n_step_returns(rewards, terminated, 0.5, 2)
    assert returns.tolist() == [2.0, 3.5, 3.0]
    assert discounts.tolist() == [0.25, 0.0, 0.0]
    assert math.isclose(float(returns[0]), 1 + 0.5 * 2)
