"""Task families and their gymnasium ids under the ``mattar/`` namespace.

``gym.make("mattar/Spread-4-v0")`` returns a :class:`~sb3_mattar.common.team_env.TeamEnv` (no
gymnasium wrappers: the task truncates itself at its step limit). ``make_parallel_env(id)`` gives
the PettingZoo ``ParallelEnv`` of a task.

Ids: ``mattar/Spread-<N>-v0`` (N = 2..12, 15), ``mattar/Gather-<N>-v0`` (N = 2..15),
``mattar/Navigation-<k>-v0`` (source goals k = 0..7), ``mattar/Navigation-unseen-<k>-v0``,
``mattar/Navigation-v0`` (pass ``goal=(row, col)``), ``mattar/MPESpread-<N>-v0`` (N = 2..10: mpe2's
``simple_spread`` re-implemented as a batched numpy core, no mpe2 needed) and ``mattar/MPE2Spread-<N>-v0``
(the same task run by mpe2 itself, needs the ``mpe`` extra).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
from pettingzoo import ParallelEnv

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore
from sb3_mattar.common.team_env import TeamEnv
from sb3_mattar.envs.grid import GATHER_SIZES, SPREAD_SIZES, GatherEnv, SpreadEnv
from sb3_mattar.envs.mpe import MPESpreadEnv
from sb3_mattar.envs.mpe_core import BatchedMPESpreadEnv, MPESpreadCore
from sb3_mattar.envs.navigation import SOURCE_GOALS, UNSEEN_GOALS, NavigationEnv
from sb3_mattar.envs.smax import make_unsupported_map, smax_tasks, unsupported_smax_ids

NAMESPACE = "mattar"
MPE_SIZES = tuple(range(2, 11))

# task id -> (ParallelEnv class, keyword arguments)
TASKS: dict[str, tuple[Callable[..., ParallelEnv], dict[str, Any]]] = {}
for _n in SPREAD_SIZES:
    TASKS[f"{NAMESPACE}/Spread-{_n}-v0"] = (SpreadEnv, {"n_agents": _n})
for _n in GATHER_SIZES:
    TASKS[f"{NAMESPACE}/Gather-{_n}-v0"] = (GatherEnv, {"n_agents": _n})
for _k in range(len(SOURCE_GOALS)):
    TASKS[f"{NAMESPACE}/Navigation-{_k}-v0"] = (NavigationEnv, {"goal": SOURCE_GOALS[_k]})
for _k in range(len(UNSEEN_GOALS)):
    TASKS[f"{NAMESPACE}/Navigation-unseen-{_k}-v0"] = (NavigationEnv, {"goal": UNSEEN_GOALS[_k]})
TASKS[f"{NAMESPACE}/Navigation-v0"] = (NavigationEnv, {})
for _n in MPE_SIZES:
    TASKS[f"{NAMESPACE}/MPESpread-{_n}-v0"] = (BatchedMPESpreadEnv, {"n_agents": _n})
    TASKS[f"{NAMESPACE}/MPE2Spread-{_n}-v0"] = (MPESpreadEnv, {"n_agents": _n})
TASKS.update(smax_tasks())  # SMAX (sb3_mattar/envs/smax.py, the `smax` extra): JAX is imported only when a map is built


def _task_entry(task: str) -> tuple[str, Callable[..., ParallelEnv], dict[str, Any]]:
    task_id = task if task.startswith(f"{NAMESPACE}/") else f"{NAMESPACE}/{task}"
    if task_id not in TASKS:
        raise KeyError(f"unknown task {task!r}; known tasks: {sorted(TASKS)}")
    cls, kwargs = TASKS[task_id]
    return task_id, cls, kwargs


def make_parallel_env(task: str, **kwargs: Any) -> ParallelEnv:
    """The PettingZoo ``ParallelEnv`` of a registered task, e.g. ``make_parallel_env("mattar/Spread-4-v0")``.

    :param task: a task id (the ``mattar/`` prefix may be left out).
    :param kwargs: keyword arguments of the family class (they override the id's defaults).
    """
    task_id, cls, defaults = _task_entry(task)
    kwargs = {**defaults, **kwargs}
    if task_id == f"{NAMESPACE}/Navigation-v0":
        if kwargs.get("goal") is None:
            raise ValueError('mattar/Navigation-v0 needs a goal: gym.make("mattar/Navigation-v0", goal=(row, col))')
    else:
        kwargs.setdefault("task_id", task_id)
    return cls(**kwargs)


def make_team_env(task: str, invalid_action: str = "raise", **kwargs: Any) -> gym.Env:
    """Gymnasium entry point of every ``mattar/`` id: the task's ParallelEnv wrapped in a TeamEnv.

    :param task: the task id.
    :param invalid_action: TeamEnv's handling of actions outside the mask (``"raise"`` or ``"noop"``).
    :param kwargs: keyword arguments of the family class.
    """
    penv = make_parallel_env(task, **kwargs)
    env = TeamEnv(penv, task_id=getattr(penv, "task_id", task), invalid_action=invalid_action)
    if isinstance(penv, NavigationEnv):
        env.goal = penv.goal  # every Navigation env exposes its goal, the gymnasium one too
    return env


def make_batched_core(task: str, n_envs: int, **kwargs: Any) -> BatchedTaskCore | None:
    """A batched core with ``n_envs`` copies of a task, or None if it has none (the mpe2-backed ``MPE2Spread``)."""
    penv = make_parallel_env(task, **kwargs)
    if isinstance(penv, BatchedParallelEnv):
        return penv.core.spawn(n_envs)
    return None


def _register_all() -> None:
    """Every task of :data:`TASKS` as a gymnasium id (and the MMM ids, which say why SMAX cannot make them)."""
    for task_id in TASKS:
        if task_id in gym.registry:  # importing twice (or reloading) must not fail
            continue
        gym.register(
            id=task_id,
            entry_point="sb3_mattar.envs:make_team_env",
            kwargs={"task": task_id},
            order_enforce=False,
            disable_env_checker=True,
        )
    for env_id, map_name in unsupported_smax_ids().items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=make_unsupported_map, kwargs={"map_name": map_name}, disable_env_checker=True)


_register_all()

__all__ = [
    "TASKS",
    "BatchedMPESpreadEnv",
    "BatchedParallelEnv",
    "BatchedTaskCore",
    "GatherEnv",
    "MPESpreadCore",
    "MPESpreadEnv",
    "NavigationEnv",
    "SpreadEnv",
    "make_batched_core",
    "make_parallel_env",
    "make_team_env",
]
