"""The TD targets and the masked TD loss, as pure functions."""

from __future__ import annotations

import pytest
import torch as th

from sb3_mattar.mattar.losses import masked_td_loss, td_targets

GAMMA = 0.9


def _episodes() -> tuple[th.Tensor, ...]:
    """Two episodes padded to T = 4: one terminated after 3 steps, one truncated after 4."""
    reward = th.tensor([[0.0, 0.0, 1.0, 0.0], [0.5, 0.0, 0.0, 0.25]])
    terminated = th.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    filled = th.tensor([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    next_values = th.tensor([[2.0, 3.0, 7.0, 9.0], [1.0, 2.0, 3.0, 4.0]])
    return reward, terminated, filled, next_values


def test_one_step_targets():
    reward, terminated, filled, v = _episodes()
    targets = td_targets(reward, terminated, filled, v, GAMMA, 0.0)
    assert th.allclose(targets, reward + GAMMA * (1 - terminated) * v)


def test_lambda_one_is_the_discounted_return_with_bootstrap_at_truncation():
    reward, terminated, filled, v = _episodes()
    targets = td_targets(reward, terminated, filled, v, GAMMA, 1.0)
    # terminated episode: Monte Carlo return, nothing after the terminal step
    assert th.allclose(targets[0, :3], th.tensor([GAMMA**2 * 1.0, GAMMA * 1.0, 1.0]))
    # truncated episode: the return bootstraps from V after its last step (4.0)
    g3 = 0.25 + GAMMA * 4.0
    g2 = 0.0 + GAMMA * g3
    g1 = 0.0 + GAMMA * g2
    g0 = 0.5 + GAMMA * g1
    assert th.allclose(targets[1], th.tensor([g0, g1, g2, g3]))


def test_intermediate_lambda_by_hand():
    reward, terminated, filled, v = _episodes()
    lam = 0.6
    targets = td_targets(reward, terminated, filled, v, GAMMA, lam)
    g3 = 0.25 + GAMMA * 4.0
    g2 = 0.0 + GAMMA * ((1 - lam) * 3.0 + lam * g3)
    g1 = 0.0 + GAMMA * ((1 - lam) * 2.0 + lam * g2)
    g0 = 0.5 + GAMMA * ((1 - lam) * 1.0 + lam * g1)
    assert th.allclose(targets[1], th.tensor([g0, g1, g2, g3]))
    # padding after the terminal step never leaks into the filled steps
    changed = v.clone()
    changed[0, 3] = 1e6
    assert th.allclose(td_targets(reward, terminated, filled, changed, GAMMA, lam)[0, :3], targets[0, :3])


@pytest.mark.parametrize("n_tasks", [1, 2])
def test_masked_loss_averages_each_task_over_its_filled_steps(n_tasks):
    _, _, filled, _ = _episodes()
    values = th.tensor([[1.0, 2.0, 3.0, 100.0], [0.0, 0.0, 0.0, 2.0]])
    targets = th.zeros(2, 4)
    loss = masked_td_loss(values, targets, filled, n_tasks)
    first, second = (1 + 4 + 9) / 3, 4 / 4
    expected = first + second if n_tasks == 2 else (1 + 4 + 9 + 4) / 7
    assert loss.item() == pytest.approx(expected)
