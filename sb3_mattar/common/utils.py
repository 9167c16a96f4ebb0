"""Helpers shared by the algorithm: turning "a task" (id, env, VecEnv) into a VecEnv and its facts."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.vec_env import EnvCopyError, make_team_vec_env

TEAM_OBS_KEYS = ("obs", "state", "action_mask")


def make_task_vec_env(
    env: Any,
    n_envs: int = 1,
    seed: int | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    verbose: int = 0,
) -> VecEnv:
    """A VecEnv of ``n_envs`` copies of a task given as a ``mattar/...`` id, gymnasium id, TeamEnv,
    PettingZoo ParallelEnv or VecEnv (through :func:`sb3_mattar.common.vec_env.make_team_vec_env`).

    An env instance that cannot be copied runs alone (``n_envs=1``), with a note at ``verbose >= 1``.
    """
    kwargs = {"seed": seed, "vec_env_cls": vec_env_cls, "env_kwargs": env_kwargs, "verbose": verbose}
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
    what = type(original).__name__ if original is not None else type(vec_env).__name__
    if not isinstance(obs_space, spaces.Dict) or any(k not in obs_space.spaces for k in TEAM_OBS_KEYS):
        raise TypeError(
            f"expected a PettingZoo ParallelEnv or a TeamEnv (observation space Dict with keys {TEAM_OBS_KEYS}), "
            f"got {what} with observation space {obs_space}"
        )
    if not isinstance(act_space, spaces.MultiDiscrete):
        raise TypeError(f"expected a team action space MultiDiscrete([n_actions] * n_agents), got {what} with {act_space}")


def _first_attr(vec_env: VecEnv, name: str) -> Any:
    value = getattr(vec_env, name, None)
    if value is not None:
        return value
    try:
        return vec_env.get_attr(name, indices=[0])[0]
    except (AttributeError, IndexError):
        return None


def task_layout(vec_env: VecEnv) -> EntityLayout:
    """The entity layout of a team VecEnv (flat fallback from the spaces when it declares none)."""
    try:
        from sb3_mattar.common.vec_env import get_layout
    except ImportError:  # pragma: no cover
        get_layout = None
    layout = get_layout(vec_env) if get_layout is not None else _first_attr(vec_env, "layout")
    if layout is None:
        obs = vec_env.observation_space["obs"]
        mask = vec_env.observation_space["action_mask"]
        layout = EntityLayout.flat(obs.shape[0], obs.shape[1], vec_env.observation_space["state"].shape[0], mask.shape[1])
    if isinstance(layout, dict):
        layout = EntityLayout.from_dict(layout)
    return layout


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


# -- torch threads ---------------------------------------------------------------------------------
F = TypeVar("F", bound=Callable[..., Any])


def check_n_threads(n_threads: Any) -> int | None:
    """``n_threads`` if it is None or a whole number >= 1, else a ValueError that names the allowed values."""
    if n_threads is None:
        return None
    if isinstance(n_threads, bool) or not isinstance(n_threads, int) or n_threads < 1:
        raise ValueError(f"n_threads must be None (leave torch's setting alone) or an int >= 1, got {n_threads!r}")
    return n_threads


@contextlib.contextmanager
def torch_threads(n_threads: int | None) -> Iterator[None]:
    """Run a block with ``n_threads`` torch intra-op threads, then restore the caller's setting.

    ``None`` leaves torch's setting alone. The library's networks are small: on a small or shared
    CPU one thread is much faster than torch's default of one per core (``benchmarks/threads.py``),
    while the caller's own torch code keeps whatever it asked for.
    """
    if n_threads is None:
        yield
        return
    previous = th.get_num_threads()
    if previous == n_threads:
        yield
        return
    th.set_num_threads(n_threads)
    try:
        yield
    finally:
        th.set_num_threads(previous)


def with_torch_threads(method: F) -> F:
    """Decorate a method so it runs under ``torch_threads(self.n_threads)`` (see :func:`torch_threads`)."""

    @functools.wraps(method)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        with torch_threads(getattr(self, "n_threads", None)):
            return method(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]
