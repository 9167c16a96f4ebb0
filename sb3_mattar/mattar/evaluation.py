"""Acting with a trained model: checked inputs, one step of greedy / epsilon-greedy team actions, and
whole evaluation episodes (what :meth:`MATTAR.predict` and :meth:`MATTAR.evaluate` run)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.tasks import get_layout, task_id_of
from sb3_mattar.common.validation import check_finite_array, check_mask, check_recurrent_state

if TYPE_CHECKING:
    from sb3_mattar.mattar.mattar import MATTAR


def act(
    model: MATTAR,
    obs: np.ndarray,
    mask: np.ndarray,
    state: np.ndarray | None,
    episode_start: np.ndarray | None,
    deterministic: bool,
    layout: EntityLayout,
    z: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Team actions for checked observations ``[N, n_agents, obs_dim]`` and masks, and the next GRU states.

    ``deterministic=False`` explores with the model's ``exploration_final_eps``.
    """
    n = obs.shape[0]
    if state is not None:
        state = checked_state(state, n, layout, model)
    hidden = hidden_from_state(state, n, layout.n_agents, model.policy.agent_net.state_dim, episode_start, model.device)
    actions, hidden = model.policy.act(
        th.as_tensor(obs, dtype=th.float32, device=model.device),
        th.as_tensor(mask, device=model.device),
        layout,
        model._z_tensor(z, n),
        hidden,
        epsilon=0.0 if deterministic else model.exploration_final_eps,
        rng=model._rng,
    )
    return actions, hidden.view(n, layout.n_agents, -1).cpu().numpy()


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


def checked_state(state: Any, n: int, layout: EntityLayout, model: MATTAR) -> np.ndarray:
    """``predict``'s recurrent ``state`` for ``n`` teams: ``[n, n_agents, state_dim]`` (``[n_agents, state_dim]``
    for one team), finite, with values the agent network can produce."""
    net = model.policy.agent_net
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


def evaluate_task(
    model: MATTAR,
    env: Any,
    n_episodes: int,
    deterministic: bool,
    task_id: str | None,
    z: np.ndarray | None,
    n_envs: int | None,
    seed: int | None,
) -> dict[str, Any]:
    """:meth:`MATTAR.evaluate` on one task: its success rate, returns and lengths over ``n_episodes``."""
    owned = not isinstance(env, VecEnv)
    # an env instance gets copies when it can be rebuilt, else it runs alone
    vec_env = model._make_vec_env(env, n_envs=n_envs or min(n_episodes, 8), seed=seed)
    try:
        task_id = task_id or task_id_of(env, vec_env, default="")
        if z is None and not model.use_task_rep and task_id not in model.task_registry:
            # without task representations any task of the family runs as it is: z is never read
            z = np.zeros(model.task_rep_dim, dtype=np.float32)
        if z is None:
            model.get_task(task_id)
        else:
            task_id = task_id or None
        returns, lengths, successes = run_episodes(model, vec_env, n_episodes, deterministic, task_id, z)
    finally:
        if owned:
            vec_env.close()
    return {
        "task_id": task_id,
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_length": float(np.mean(lengths)),
        "n_episodes": len(returns),
    }


def run_episodes(
    model: MATTAR, vec_env: VecEnv, n_episodes: int, deterministic: bool, task_id: str | None, z: np.ndarray | None
) -> tuple[list[float], list[int], list[float]]:
    """Run ``n_episodes`` episodes (spread evenly over the copies); their returns, lengths and successes."""
    layout = get_layout(vec_env)
    if task_id in model.task_registry:
        layout.check_compatible(model.model_layout, name=f"task {task_id!r}", other_name="the model")
    elif z is None:
        raise KeyError(f"unknown task {task_id!r}; known tasks: {model.task_ids}: pass z= or register it")
    else:
        # evaluating an arbitrary env with a given z: register-free, layout from the env
        model._check_layout(layout, task_id or "env")
        task_id = None
    n = vec_env.num_envs
    targets = np.array([(n_episodes + i) // n for i in range(n)])
    counts = np.zeros(n, dtype=int)
    cur_ret, cur_len = np.zeros(n), np.zeros(n, dtype=int)
    returns, lengths, successes = [], [], []
    obs, state = vec_env.reset(), None
    starts = np.ones(n, dtype=bool)
    while (counts < targets).any():
        if task_id is not None:
            actions, state = model.predict(obs, state, starts, deterministic, task_id=task_id, z=z)
        else:  # an env outside the registry: the given z and the env's own layout
            obs_array = np.asarray(obs["obs"], dtype=np.float32)
            mask = checked_mask(obs_array, obs["action_mask"], layout, None)
            actions, state = act(
                model, obs_array, mask, state, starts, deterministic, layout, checked_z(z, model.task_rep_dim)
            )
        obs, rewards, dones, infos = vec_env.step(actions)
        cur_ret += rewards
        cur_len += 1
        starts = dones
        for i in np.flatnonzero(dones):
            if counts[i] < targets[i]:
                returns.append(float(cur_ret[i]))
                lengths.append(int(cur_len[i]))
                successes.append(float(infos[i].get("is_success", False)))
                counts[i] += 1
            cur_ret[i], cur_len[i] = 0.0, 0
    return returns, lengths, successes
