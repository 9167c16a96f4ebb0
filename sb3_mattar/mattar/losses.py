"""The losses as pure functions (no model state), so each is tested on its own: the TD targets and loss of the
value decomposition, and the transfer objective over mu (the explainer's J is
:meth:`~sb3_mattar.mattar.explainer.RepresentationExplainer.loss`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th

from sb3_mattar.common.validation import check_finite_loss
from sb3_mattar.mattar.networks import MASKED_LOGIT

if TYPE_CHECKING:
    from sb3_mattar.common.layout import EntityLayout
    from sb3_mattar.mattar.buffers import EpisodeBatch
    from sb3_mattar.mattar.policies import PINPolicy


def td_targets(
    reward: th.Tensor,
    terminated: th.Tensor,
    filled: th.Tensor,
    next_values: th.Tensor,
    gamma: float,
    td_lambda: float = 0.0,
) -> th.Tensor:
    """TD(lambda) targets of a batch of episodes (``td_lambda=0``: the 1-step targets).

    ``G_t = r_t + gamma (1 - term_t) [(1 - lambda) V_{t+1} + lambda G_{t+1}]``, where ``G_{t+1}`` is
    replaced by ``V_{t+1}`` after the last filled step of an episode: a truncated episode
    bootstraps from the value of its last observation, a terminated one from nothing.

    :param reward: ``[B, T]`` team rewards.
    :param terminated: ``[B, T]`` 1 where the step ended the episode in a terminal state.
    :param filled: ``[B, T]`` 1 on the steps of an episode, 0 on padding.
    :param next_values: ``[B, T]`` target-network value of the next state, ``V_{t+1}``.
    :param gamma: discount factor.
    :param td_lambda: the lambda of TD(lambda), in [0, 1].
    :return: ``[B, T]`` targets (meaningless on padding: mask with ``filled``).
    """
    not_done = 1.0 - terminated
    if td_lambda == 0.0:
        return reward + gamma * not_done * next_values
    targets = th.empty_like(reward)
    # G_T does not exist: the step after the last one always bootstraps from V
    next_return = next_values[:, -1]
    for t in range(reward.shape[1] - 1, -1, -1):
        if t < reward.shape[1] - 1:
            # continue the lambda-return only inside the episode
            next_return = th.where(filled[:, t + 1] > 0, targets[:, t + 1], next_values[:, t])
        targets[:, t] = reward[:, t] + gamma * not_done[:, t] * (
            (1.0 - td_lambda) * next_values[:, t] + td_lambda * next_return
        )
    return targets


def masked_td_loss(values: th.Tensor, targets: th.Tensor, filled: th.Tensor, n_tasks: int = 1) -> th.Tensor:
    """Mean squared TD error over the filled steps of each task's part of the batch, summed over tasks.

    :param values: ``[B, T]`` Q_tot of the taken actions.
    :param targets: ``[B, T]`` TD targets (no gradient).
    :param filled: ``[B, T]`` 1 on real steps.
    :param n_tasks: the batch stacks ``n_tasks`` tasks in equal parts along B.
    """
    td = (values - targets) * filled
    n_filled = filled.reshape(n_tasks, -1).sum(1)
    return ((td**2).reshape(n_tasks, -1).sum(1) / n_filled).sum()


def transfer_objective(
    prediction_loss: th.Tensor, mu: th.Tensor, own_fit: th.Tensor, lambda_h: float, lambda_loc: float
) -> tuple[th.Tensor, th.Tensor]:
    """The objective minimised over mu at transfer, and mu's entropy (paper Section 2.1, plus a locality term).

    ``J(sum_i mu_i z_i) + lambda_h * H(mu) + lambda_loc * sum_i mu_i J(z_i)``, with ``H(mu) = -sum_i mu_i log mu_i``.
    A positive ``lambda_h`` *minimises* the entropy (a sparse mu). ``lambda_loc`` charges each source's weight
    with that source's own loss on the new data, so a mixture is made of sources that each explain it
    (0: the paper's objective).

    :param prediction_loss: ``J`` of the blended representation on a batch of the new task (scalar).
    :param mu: ``[n_sources]`` weights on the simplex.
    :param own_fit: ``[n_sources]`` each source's own ``J(z_i)`` on the new task (no gradient).
    :param lambda_h: weight of the entropy.
    :param lambda_loc: weight of the locality term.
    """
    entropy = -(mu * th.log(mu.clamp(min=1e-12))).sum()
    return prediction_loss + lambda_h * entropy + lambda_loc * (mu @ own_fit), entropy


def team_td_loss(
    policy: PINPolicy,
    batch: EpisodeBatch,
    layout: EntityLayout,
    z: th.Tensor | None,
    gamma: float,
    td_lambda: float,
    n_tasks: int = 1,
    device: th.device | str = "cpu",
) -> tuple[th.Tensor, th.Tensor]:
    """Masked double-Q TD loss of a batch of episodes and the mean chosen Q_tot.

    The batch holds ``n_tasks`` tasks of one layout, stacked in equal parts; the loss is summed over
    the tasks, each task's loss averaged over its own filled steps.

    :param policy: the team policy (online and target agent networks and mixers).
    :param batch: episodes ``[B, T+1, ...]`` from :meth:`~sb3_mattar.mattar.buffers.EpisodeBuffer.sample`.
    :param layout: the entity layout the batch's tasks share.
    :param z: per-sample task representations ``[B, m]``, or None without them.
    :param gamma: discount factor.
    :param td_lambda: lambda of the TD(lambda) targets (0: 1-step).
    :param n_tasks: how many tasks the batch stacks.
    :param device: where the networks live.
    """
    obs, state, avail = (x.to(device) for x in (batch.obs, batch.state, batch.avail))
    actions, reward, terminated, filled = (x.to(device) for x in batch[3:])
    prev = policy.agent_net.previous_actions(actions)  # None unless the network reads them
    with policy.autocast():  # the networks' passes (PINPolicy's autocast_dtype); the loss below in fp32
        q, _ = policy.agent_net(obs, layout, z, prev_actions=prev)  # [B, T+1, n, A], online over the whole sequence
        q_taken = q[:, :-1].gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        q_tot = policy.mixer(q_taken, state[:, :-1], layout, z)
        with th.no_grad():
            q_target, _ = policy.agent_net_target(obs, layout, z, prev_actions=prev)
            # double Q: the online network picks the next action among the available ones
            next_actions = q[:, 1:].detach().masked_fill(~avail[:, 1:], MASKED_LOGIT).argmax(-1, keepdim=True)
            q_next = q_target[:, 1:].gather(-1, next_actions).squeeze(-1)
            target_tot = policy.mixer_target(q_next, state[:, 1:], layout, z)
    q_tot = q_tot.float()
    with th.no_grad():
        targets = td_targets(reward, terminated, filled, target_tot.float(), gamma, td_lambda)
    loss = masked_td_loss(q_tot, targets, filled, n_tasks)
    return loss, (q_tot.detach() * filled).sum() / filled.sum()


def check_update(
    optimizer: th.optim.Optimizer,
    loss: th.Tensor,
    grad_norm: th.Tensor,
    group_losses: list[th.Tensor],
    group_tasks: list[list[str]],
    update: int,
) -> None:
    """Raise if an update's TD loss or gradient norm is NaN / infinite (one scalar sync per update).

    Called before the optimizer step, so a non-finite loss or gradient never reaches the parameters
    (the gradients are cleared first).

    :param optimizer: the optimizer about to step.
    :param loss: the update's summed TD loss.
    :param grad_norm: the gradient norm before clipping.
    :param group_losses: the loss of each layout group in the update.
    :param group_tasks: the task ids of each group (named in the error).
    :param update: the update's number (1-based), named in the error.
    :raise NonFiniteError: naming the update and the tasks.
    """
    if bool(th.isfinite(loss + grad_norm)):
        return
    optimizer.zero_grad(set_to_none=True)
    where = f"at update {update}"
    if not th.isfinite(loss):
        pairs = zip(group_losses, group_tasks, strict=True)
        bad = [task for part, tasks in pairs if not th.isfinite(part) for task in tasks]
        check_finite_loss(float(loss.detach()), "TD loss", f"{where} (tasks {bad})")
    every = [task for tasks in group_tasks for task in tasks]
    check_finite_loss(float(grad_norm.detach()), "gradient norm of the TD loss", f"{where} (tasks {every})")
