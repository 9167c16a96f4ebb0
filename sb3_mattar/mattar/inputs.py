"""The inputs of acting, checked: what :meth:`~sb3_mattar.mattar.base.TeamAlgorithm.predict` is given
(observations and action masks, the recurrent state, a z) before it reaches the networks."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.validation import check_finite_array, check_mask, check_recurrent_state

if TYPE_CHECKING:
    from sb3_mattar.mattar.networks import AgentNetwork


def checked_mask(obs: np.ndarray, action_mask: Any, layout: EntityLayout, task_id: str | None) -> np.ndarray:
    """Check observations ``[N, n_agents, obs_dim]`` and the action mask; return the mask as bool ``[N, n, A]``."""
    name = "observation" if task_id is None else f"task {task_id!r}: observation"
    check_finite_array(obs, f"{name} 'obs'", agent_axis=1)
    mask = np.asarray(action_mask)
    if mask.size != obs.shape[0] * layout.n_agents * layout.n_actions:
        raise ValueError(
            f"action_mask has shape {mask.shape}, expected [{obs.shape[0]}, {layout.n_agents}, {layout.n_actions}] "
            f"(teams, agents, actions) for observations of shape {obs.shape}"
        )
    mask = mask.reshape(obs.shape[0], layout.n_agents, layout.n_actions)
    check_mask(mask, f"{name} 'action_mask'")
    return mask.astype(bool)


def checked_state(state: Any, n: int, layout: EntityLayout, net: AgentNetwork) -> np.ndarray:
    """``predict``'s recurrent ``state`` for ``n`` teams: ``[n, n_agents, state_dim]`` (``[n_agents, state_dim]``
    for one team), finite, with values the agent network can produce."""
    shape = (n, layout.n_agents, net.state_dim)
    if n == 1 and isinstance(state, np.ndarray) and state.shape == shape[1:]:
        state = state[None]
    where = "state (the recurrent state the previous predict call returned, None at an episode's start)"
    return check_recurrent_state(state, where, shape, net.hidden_dim, layout.n_actions if net.last_action else None)


def checked_z(z: Any, dim: int) -> np.ndarray:
    """A task representation given by the caller: shape ``(dim,)``, finite."""
    z = np.asarray(z, dtype=np.float32)
    if z.shape != (dim,):
        raise ValueError(f"z must have shape ({dim},) (task_rep_dim), got {z.shape}")
    check_finite_array(z, "z")
    return z


def hidden_from_state(
    state: np.ndarray | None,
    n: int,
    n_agents: int,
    hidden_dim: int,
    episode_start: np.ndarray | None,
    device: th.device | str,
) -> th.Tensor:
    """The recurrent input state ``[1, n * n_agents, hidden_dim]`` (``hidden_dim``: the network's
    ``state_dim``) from ``predict``'s ``state`` (None: zeros), zeroed where an episode starts."""
    if state is None:
        hidden = np.zeros((n, n_agents, hidden_dim), dtype=np.float32)
    else:
        hidden = np.array(state, dtype=np.float32).reshape(n, n_agents, hidden_dim)
    if episode_start is not None:
        hidden[np.asarray(episode_start, dtype=bool).reshape(-1)] = 0.0
    return th.as_tensor(hidden, device=device).reshape(1, n * n_agents, hidden_dim)
