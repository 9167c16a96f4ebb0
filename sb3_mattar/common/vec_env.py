"""TeamVecEnv: n_envs copies of one of our numpy task families as a single SB3 VecEnv.

All copies step in one vectorised numpy call (see :class:`~sb3_mattar.common.batched.BatchedTaskCore`).
It follows SB3's VecEnv conventions: done copies reset themselves, ``infos[i]["terminal_observation"]``
holds the last observation, ``infos[i]["TimeLimit.truncated"]`` marks a time limit, and at the end of
an episode ``infos[i]["is_success"]`` and ``infos[i]["episode"] = {"r", "l", "t"}`` (as SB3's
``Monitor`` writes them, so SB3's logging and ``evaluate_policy`` work).

:func:`make_team_vec_env` turns any accepted description of a task into a VecEnv.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore
from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.team_env import TaskContractError, TeamEnv, flat_layout, is_team_space, team_spaces
from sb3_mattar.common.validation import check_array


class TeamVecEnv(VecEnv):
    """``n_envs`` copies of a batched task family (Spread, Gather, Navigation) as one SB3 VecEnv.

    Spaces are those of :class:`TeamEnv`. Copy ``i`` seeded with ``s`` (``seed(s0)`` gives copy
    ``i`` the seed ``s0 + i``) follows exactly the trajectory of a ``TeamEnv`` reset with seed ``s``.

    :param env: a ``mattar/...`` id of a batched family, a family's ParallelEnv or a batched core.
    :param n_envs: number of copies.
    :param env_kwargs: keyword arguments of the family (with an id).
    """

    def __init__(
        self,
        env: str | BatchedParallelEnv | BatchedTaskCore,
        n_envs: int = 1,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        self.core = _batched_core(env, n_envs, env_kwargs)
        self.layout: EntityLayout = self.core.layout
        obs_space, act_space = team_spaces(self.layout)
        super().__init__(self.core.n_envs, obs_space, act_space)
        n = self.core.n_agents
        self._agent_index = np.arange(n)[None, :]
        self._env_index = np.arange(self.num_envs)[:, None]
        self._actions = np.zeros((self.num_envs, n), dtype=np.int64)
        self._mask = np.ones((self.num_envs, n, self.core.n_actions), dtype=np.int8)
        self._returns = np.zeros(self.num_envs, dtype=np.float64)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)
        self._t_start = time.time()

    # -- facts shared by every copy -------------------------------------------------------------
    @property
    def episode_limit(self) -> int:
        return self.core.episode_limit

    @property
    def task_id(self) -> str | None:
        return self.core.task_id

    # -- VecEnv API -----------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        options = [opt or None for opt in self._options]
        self.core.reset(seeds=self._seeds, options=options)
        self._reset_seeds()
        self._reset_options()
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._observe()

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        if actions.size != self._actions.size:
            raise TaskContractError(
                f"expected actions of shape {self._actions.shape} (n_envs, n_agents), got shape {actions.shape}"
            )
        self._actions = actions.reshape(self._actions.shape).astype(np.int64, copy=False)

    def step_wait(self) -> VecEnvStepReturn:
        actions = self._actions
        self._check_actions(actions)
        reward, terminated, truncated, success = self.core.step(actions)
        self._returns += reward
        self._lengths += 1
        dones = terminated | truncated
        obs = self._observe()
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": False} for _ in range(self.num_envs)]
        if dones.any():
            ended = np.flatnonzero(dones)
            for i in ended:
                infos[i] = {
                    "terminal_observation": {key: value[i].copy() for key, value in obs.items()},
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                    "is_success": bool(success[i]),
                    "episode": {
                        "r": float(self._returns[i]),
                        "l": int(self._lengths[i]),
                        "t": round(time.time() - self._t_start, 6),
                    },
                }
            self.core.reset(ended)
            self._returns[ended] = 0.0
            self._lengths[ended] = 0
            obs = self._observe()
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        return None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name in ("layout", "episode_limit", "task_id"):
            value = getattr(self, attr_name)
        elif attr_name == "render_mode":
            value = None
        elif attr_name in ("observation_space", "action_space"):
            value = getattr(self, attr_name)
        elif hasattr(self.core, attr_name):
            value = getattr(self.core, attr_name)
        else:
            raise AttributeError(f"{type(self.core).__name__} has no attribute {attr_name!r}")
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        # one core serves every copy: a value applies to all of them
        setattr(self.core, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        idx = list(self._get_indices(indices))
        if method_name == "action_masks":
            return [self._mask[i].astype(bool) for i in idx]
        if method_name == "state":
            state = self.core.state()
            return [state[i] for i in idx]
        if method_name == "set_positions":
            return [self.core.set_positions(*method_args, index=i, **method_kwargs) for i in idx]
        raise AttributeError(f"TeamVecEnv.env_method knows 'action_masks', 'state', 'set_positions', not {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        # TeamVecEnv writes Monitor's "episode" infos itself, so it counts as Monitor-wrapped
        return [wrapper_class is Monitor for _ in self._get_indices(indices)]

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        seeds = super().seed(seed)
        self.action_space.seed(seeds[0])
        return seeds

    # -- checkpoints ----------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any] | None:
        """The running episodes of every copy as plain data (None if the family cannot save them)."""
        core = self.core.get_state()
        if core is None:
            return None
        seeds = [None if s is None else int(s) for s in self._seeds]
        return {"core": core, "returns": self._returns.copy(), "lengths": self._lengths.copy(), "seeds": seeds}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue the running episodes :meth:`get_state` saved (same task and number of copies).

        Every field is checked before anything is assigned (ValueError naming the field).
        """
        returns = check_array(state["returns"], "saved env state 'returns'", self._returns.shape, "f")
        lengths = check_array(state["lengths"], "saved env state 'lengths'", self._lengths.shape, "iu")
        if lengths.min() < 0 or lengths.max() > self.core.episode_limit:
            raise ValueError(
                f"saved env state 'lengths' (episode lengths so far) {lengths.tolist()} is outside "
                f"[0, {self.core.episode_limit}]"
            )
        seeds = state["seeds"]
        if not isinstance(seeds, list) or len(seeds) != self.num_envs or not all(s is None or type(s) is int for s in seeds):
            raise ValueError(f"saved env state 'seeds' must be a list of {self.num_envs} ints or None, got {seeds!r:.200}")
        self.core.set_state(state["core"])
        self._returns[:] = returns
        self._lengths[:] = lengths
        self._seeds = [None if s is None else int(s) for s in seeds]
        self._mask = self.core.action_mask()

    # -- helpers --------------------------------------------------------------------------------
    def _observe(self) -> dict[str, np.ndarray]:
        self._mask = self.core.action_mask()
        return {"obs": self.core.obs(), "state": self.core.state(), "action_mask": self._mask}

    def _check_actions(self, actions: np.ndarray) -> None:
        if actions.min() < 0 or actions.max() >= self.core.n_actions:
            raise TaskContractError(f"actions must be in [0, {self.core.n_actions}), got {actions.tolist()}")
        ok = self._mask[self._env_index, self._agent_index, actions]
        if not ok.all():
            env_i, agent_i = (int(v[0]) for v in np.nonzero(ok == 0))
            available = np.flatnonzero(self._mask[env_i, agent_i]).tolist()
            raise TaskContractError(
                f"action {int(actions[env_i, agent_i])} of agent {agent_i} in env {env_i} is outside its action mask: "
                f"available actions are {available}"
            )


def _batched_core(env: Any, n_envs: int, env_kwargs: dict[str, Any] | None) -> BatchedTaskCore:
    if isinstance(env, str):
        penv = _batched_family(env, env_kwargs)
        if penv is None:
            raise TypeError(f"task {env!r} has no batched core; use make_team_vec_env({env!r}) for a DummyVecEnv")
        return penv.core.spawn(n_envs)
    if isinstance(env, BatchedParallelEnv):
        # one copy: drive this env's own core (positions set on the instance stay visible)
        return env.core if n_envs == 1 else env.core.spawn(n_envs)
    if isinstance(env, BatchedTaskCore):
        if env.n_envs != n_envs:
            return env.spawn(n_envs)
        return env
    raise TypeError(
        f"TeamVecEnv needs a mattar/ task id, a batched family ParallelEnv or a BatchedTaskCore, got {type(env).__name__}"
    )


def _batched_family(env_id: str, env_kwargs: dict[str, Any] | None) -> BatchedParallelEnv | None:
    """The batched family env behind a gymnasium id, or None when the id makes anything else.

    Task ids are looked up in gymnasium's registry (:mod:`sb3_mattar.envs` registers ours), so this
    layer needs no table of tasks. Only ids whose entry point lives in this package are built to
    look inside: a user's own id is never made twice.
    """
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return None
    if not (isinstance(spec.entry_point, str) and spec.entry_point.startswith("sb3_mattar.")):
        return None
    probe = gym.make(env_id, **(env_kwargs or {}))
    penv = _batched_team_env(probe.unwrapped)
    if penv is None:
        probe.close()
    return penv


class EnvCopyError(ValueError):
    """An env instance was asked for in several copies but cannot be rebuilt."""


def copy_env(env: Any) -> tuple[Any, str]:
    """A fresh, independent copy of an env instance, and how it was made.

    A ``gym.make`` result is made again from its spec (the same id and keyword arguments, the
    same wrappers); anything else is deep-copied (a PettingZoo env built on ``EzPickle`` is then
    rebuilt from its constructor arguments).

    :raises EnvCopyError: when neither works (an env that holds a simulator process, say).
    """
    spec = getattr(env, "spec", None)
    if isinstance(env, gym.Env) and spec is not None:
        try:
            return gym.make(spec), f"gym.make({spec.id!r}, ...)"
        except Exception:  # a spec that cannot be made again here (e.g. an unregistered id): try a deep copy
            pass
    try:
        return copy.deepcopy(env), "copy.deepcopy"
    except Exception as error:
        raise EnvCopyError(f"cannot copy the {type(env).__name__} instance ({type(error).__name__}: {error})") from error


def _copies(env: gym.Env, n_envs: int, seed: int | None, vec_env_cls: type[VecEnv] | None, what: str, verbose: int) -> VecEnv:
    """The instance ``env`` itself plus ``n_envs - 1`` copies of it (:func:`copy_env`), each Monitor-wrapped."""
    envs = [env]
    how = ""
    try:
        for _ in range(n_envs - 1):
            copied, how = copy_env(env)
            envs.append(copied)
    except EnvCopyError as error:
        raise EnvCopyError(
            f"{error}, but n_envs={n_envs} copies were asked for: pass n_envs=1 to use it alone, or a task id to get copies"
        ) from error
    if verbose >= 1 and n_envs > 1:
        print(f"{what} instance: your env and {n_envs - 1} copies made with {how} (n_envs={n_envs}; n_envs=1 uses it alone)")
    monitored = [e if isinstance(e, Monitor) else Monitor(e) for e in envs]  # Monitor writes the "episode" infos
    vec_env = (vec_env_cls or DummyVecEnv)([lambda e=e: e for e in monitored])
    # distinct seeds even without one (SB3 draws a base seed): deep copies would otherwise repeat each other
    if seed is not None or n_envs > 1:
        vec_env.seed(seed)
    return vec_env


def _batched_team_env(env: Any) -> BatchedParallelEnv | None:
    """The batched family env under a plain TeamEnv that a TeamVecEnv reproduces exactly, else None."""
    if not isinstance(env, TeamEnv) or not isinstance(env.parallel_env, BatchedParallelEnv):
        return None
    penv = env.parallel_env
    same = env.episode_limit == penv.core.episode_limit and env.invalid_action == "raise" and env.task_id == penv.core.task_id
    return penv if same else None


def make_team_vec_env(
    env: Any,
    n_envs: int = 1,
    seed: int | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    verbose: int = 0,
) -> VecEnv:
    """A VecEnv with TeamEnv spaces from any description of a task.

    :param env: a ``mattar/...`` id (a fast :class:`TeamVecEnv` when its family is batched and
        ``vec_env_cls`` is None, otherwise ``vec_env_cls`` / ``DummyVecEnv`` of Monitor-wrapped
        TeamEnvs), any gymnasium id whose env is a TeamEnv, a ``TeamEnv`` instance or ``gym.make``
        result, a PettingZoo ``ParallelEnv`` instance (wrapped in a TeamEnv), or an SB3 VecEnv with
        TeamEnv spaces (returned as is). An instance is used itself; with ``n_envs > 1`` the other
        copies are made from it (:func:`copy_env`: from its gymnasium spec, else ``copy.deepcopy``;
        our batched families step all copies of their core at once), and an instance that cannot
        be copied raises :class:`EnvCopyError`.
    :param n_envs: number of copies.
    :param seed: seed of the first copy (copy i gets ``seed + i``), used at the next ``reset()``.
    :param vec_env_cls: VecEnv class for non-batched paths (``DummyVecEnv`` by default).
    :param env_kwargs: keyword arguments of the env (with an id).
    :param verbose: 1 prints a note when copies of an instance are made.
    """
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if vec_env_cls is TeamVecEnv:
        vec_env_cls = None  # asking for the batched env by name
    if isinstance(env, VecEnv):
        if not is_team_space(env.observation_space, env.action_space):
            raise TypeError(
                f"expected a VecEnv with TeamEnv spaces (Dict obs/state/action_mask, MultiDiscrete actions), got "
                f"{type(env).__name__} with {env.observation_space} and {env.action_space}"
            )
        return env
    if isinstance(env, str):
        penv = _batched_family(env, env_kwargs) if vec_env_cls is None else None
        if penv is not None:
            vec_env: VecEnv = TeamVecEnv(penv, n_envs=n_envs)
            if seed is not None:
                vec_env.seed(seed)
            return vec_env
        vec_env = make_vec_env(env, n_envs=n_envs, seed=seed, vec_env_cls=vec_env_cls, env_kwargs=env_kwargs)
        if not is_team_space(vec_env.observation_space, vec_env.action_space):
            vec_env.close()
            raise TypeError(
                f"gymnasium id {env!r} does not make a TeamEnv (expected Dict obs/state/action_mask observations and "
                f"MultiDiscrete actions, got {vec_env.observation_space} and {vec_env.action_space})"
            )
        return vec_env
    if isinstance(env, TeamEnv) or isinstance(getattr(env, "unwrapped", None), TeamEnv):
        penv = _batched_team_env(env) if n_envs > 1 and vec_env_cls is None else None
        if penv is not None:  # one of our families: n_envs copies of its core in one numpy call
            if verbose >= 1:
                print(f"TeamEnv instance of {penv.core.task_id}: {n_envs} fresh copies of its task in one TeamVecEnv")
            vec_env = TeamVecEnv(penv, n_envs=n_envs)
            if seed is not None:
                vec_env.seed(seed)
            return vec_env
        return _copies(env, n_envs, seed, vec_env_cls, "TeamEnv", verbose)
    if isinstance(env, ParallelEnv):
        if isinstance(env, BatchedParallelEnv) and vec_env_cls is None:
            vec_env = TeamVecEnv(env, n_envs=n_envs)
            if seed is not None:
                vec_env.seed(seed)
            return vec_env
        return _copies(TeamEnv(env), n_envs, seed, vec_env_cls, "ParallelEnv", verbose)
    raise TypeError(
        f"make_team_vec_env got {type(env).__name__}; it accepts a mattar/ or gymnasium env id (str), a TeamEnv, "
        "a PettingZoo ParallelEnv or an SB3 VecEnv with TeamEnv spaces"
    )


def get_layout(env: Any) -> EntityLayout:
    """The entity layout of a VecEnv (all its copies share one), a TeamEnv or a task ParallelEnv.

    A VecEnv with TeamEnv spaces whose envs declare no layout gets the flat fallback (one own
    token per observation) with a warning, as :class:`TeamEnv` does.
    """
    if isinstance(env, VecEnv):
        try:
            layout = env.get_attr("layout", indices=[0])[0]
        except AttributeError:
            layout = None
        if isinstance(layout, dict):
            layout = EntityLayout.from_dict(layout)
        if isinstance(layout, EntityLayout):
            return layout
        if is_team_space(env.observation_space, env.action_space):
            obs, mask = env.observation_space["obs"], env.observation_space["action_mask"]
            state_dim = env.observation_space["state"].shape[0]
            return flat_layout(f"the envs of {type(env).__name__}", obs.shape[0], obs.shape[1], state_dim, mask.shape[1])
    for candidate in (env, getattr(env, "unwrapped", None)):
        layout = getattr(candidate, "layout", None)
        if isinstance(layout, EntityLayout):
            return layout
    raise TypeError(
        f"cannot find an entity layout on {type(env).__name__}: expected a VecEnv with TeamEnv spaces, a TeamEnv or a "
        "task ParallelEnv"
    )
