"""One place for the facts of a task given as an id, an env or a VecEnv: its VecEnv, id, layout and step limit.

The entity layout comes from :func:`sb3_mattar.common.vec_env.get_layout` (re-exported here), so
every layer reads a task the same way.
"""

from __future__ import annotations

from typing import Any

from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.team_env import is_team_space
from sb3_mattar.common.vec_env import EnvCopyError, get_layout, make_team_vec_env

TEAM_OBS_KEYS = ("obs", "state", "action_mask")


def make_task_vec_env(env: Any, n_envs: int = 1, verbose: int = 0, **kwargs: Any) -> VecEnv:
    """:func:`sb3_mattar.common.vec_env.make_team_vec_env` (``kwargs``: its ``seed``, ``vec_env_cls``,
    ``env_kwargs``), except that an env instance that cannot be copied runs alone (``n_envs=1``, with a
    note at ``verbose >= 1``) and anything without team spaces is refused with a TypeError."""
    kwargs["verbose"] = verbose
    try:
        vec_env = make_team_vec_env(env, n_envs=n_envs, **kwargs)
    except EnvCopyError as error:
        if verbose >= 1:
            print(f"{error.args[0].split(', but')[0]}: it runs as one env (n_envs=1)")
        vec_env = make_team_vec_env(env, n_envs=1, **kwargs)
    check_team_spaces(vec_env, env)
    return vec_env


def check_team_spaces(vec_env: VecEnv, original: Any = None) -> None:
    """Raise a TypeError unless ``vec_env`` has TeamEnv spaces (Dict obs/state/action_mask, MultiDiscrete)."""
    obs_space, act_space = vec_env.observation_space, vec_env.action_space
    if is_team_space(obs_space, act_space):
        return
    what = type(original).__name__ if original is not None else type(vec_env).__name__
    if is_team_space(obs_space, spaces.MultiDiscrete([1])):
        raise TypeError(f"expected a team action space MultiDiscrete([n_actions] * n_agents), got {what} with {act_space}")
    raise TypeError(
        f"expected a PettingZoo ParallelEnv or a TeamEnv (observation space Dict with keys {TEAM_OBS_KEYS}), "
        f"got {what} with observation space {obs_space}"
    )


def _first_attr(vec_env: VecEnv, name: str) -> Any:
    value = getattr(vec_env, name, None)
    if value is not None:
        return value
    try:
        return vec_env.get_attr(name, indices=[0])[0]
    except (AttributeError, IndexError):
        return None


def task_episode_limit(vec_env: VecEnv) -> int:
    """The episode limit of a team VecEnv (``episode_limit`` attribute or the spec's max_episode_steps)."""
    limit = _first_attr(vec_env, "episode_limit")
    if limit is None:
        spec = _first_attr(vec_env, "spec")
        limit = getattr(spec, "max_episode_steps", None)
    if limit is None:
        raise ValueError(
            f"cannot find the episode limit of {type(vec_env).__name__}: give the env an `episode_limit` attribute"
        )
    return int(limit)


def task_id_of(env: Any, vec_env: VecEnv, default: str) -> str:
    """The task id of an env: the id string, the env's ``task_id``, its spec id, or ``default``."""
    if isinstance(env, str):
        return env
    for source in (env, vec_env):
        task_id = getattr(source, "task_id", None)
        if isinstance(task_id, str):
            return task_id
    task_id = _first_attr(vec_env, "task_id")
    if isinstance(task_id, str):
        return task_id
    spec = getattr(env, "spec", None) or _first_attr(vec_env, "spec")
    return getattr(spec, "id", None) or default


__all__ = ["check_team_spaces", "get_layout", "make_task_vec_env", "task_episode_limit", "task_id_of"]
