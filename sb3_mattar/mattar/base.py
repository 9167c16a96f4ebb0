"""The team algorithm every learner of this package builds on: its tasks, acting and saving.

:class:`TeamAlgorithm` is SB3's ``BaseAlgorithm`` for a team policy over several tasks: the task
registry (each task's layout and representation z, :mod:`~sb3_mattar.mattar.task_registry`),
``predict`` / ``evaluate`` on any registered task (:mod:`~sb3_mattar.mattar.evaluation`) and
pickle-free ``save`` / ``load`` (:mod:`~sb3_mattar.mattar.saving`). How the policy learns is the
subclasses' part (:class:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition`, then MATTAR).
"""

from __future__ import annotations

import io
import pathlib
import pickle
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import save_to_zip_file
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.serialization import atomic_path, model_save_path, remove_stale_temps
from sb3_mattar.common.tasks import get_layout, make_task_vec_env, task_id_of
from sb3_mattar.common.utils import check_n_threads, with_torch_threads
from sb3_mattar.common.validation import check_finite_array, check_int
from sb3_mattar.mattar.inputs import checked_mask, checked_state, checked_z, hidden_from_state
from sb3_mattar.mattar.policies import PINPolicy
from sb3_mattar.mattar.saving import PLAIN_KEY, encode_save_data, safe_load_arguments, unsafe_weights_error
from sb3_mattar.mattar.task_registry import (
    TaskInfo,
    check_task_layout,
    registered_task,
    resolve_task,
    source_representation,
)

SelfTeam = TypeVar("SelfTeam", bound="TeamAlgorithm")


class TeamAlgorithm(BaseAlgorithm):
    """A team policy over registered tasks (the base of :class:`~sb3_mattar.MATTAR`; not trained itself).

    :param policy: ``"PINPolicy"`` or a policy class.
    :param learning_rate: learning rate (constant or schedule of the remaining progress).
    :param exploration_final_eps: epsilon of ``predict(deterministic=False)`` (and the end of training's decay).
    :param n_envs: parallel copies of each task.
    :param task_rep: ``"learned"`` (z of each task) or ``"zero"`` (z = 0 on non-source tasks: the
        paper's "0 task rep." ablation).
    :param use_task_rep: False removes z from the networks (the paper's "w/o task rep." ablation).
    :param task_rep_dim: dimension m of z (>= number of source tasks).
    :param obs_dtype: storage dtype of observations and states in the buffers (``"float32"`` or ``"float16"``).
    :param vec_env_cls: VecEnv class for the task copies (default: the family's fast TeamVecEnv / DummyVecEnv).
    :param env_kwargs: keyword arguments to build envs given by id.
    :param policy_kwargs: extra arguments of the policy (network sizes, optimizer).
    :param stats_window_size: episodes averaged in the rollout statistics.
    :param tensorboard_log: TensorBoard log folder (None: no logging).
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: seed of torch, numpy, exploration, buffer sampling and the envs.
    :param device: torch device (``"auto"``).
    :param n_threads: torch threads while the library works (``learn``, ``adapt``, ``evaluate``...);
        the caller's setting is restored afterwards. Default 1: the networks are small, and on a
        small or shared CPU one thread is faster than torch's one per core, many times so when
        another job shares the cores (``benchmarks/threads.py``). None leaves torch's setting alone.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"PINPolicy": PINPolicy}
    policy: PINPolicy

    def __init__(
        self,
        policy: str | type[PINPolicy],
        learning_rate: float | Schedule,
        exploration_final_eps: float,
        n_envs: int,
        task_rep: str,
        use_task_rep: bool,
        task_rep_dim: int,
        obs_dtype: str,
        vec_env_cls: type[VecEnv] | None,
        env_kwargs: dict[str, Any] | None,
        policy_kwargs: dict[str, Any] | None,
        stats_window_size: int,
        tensorboard_log: str | None,
        verbose: int,
        seed: int | None,
        device: th.device | str,
        n_threads: int | None,
    ) -> None:
        super().__init__(
            policy,
            env=None,  # the tasks are set by the learner: SB3 would wrap a single env
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
        )
        self.n_threads = check_n_threads(n_threads)
        self.exploration_final_eps = exploration_final_eps
        self.n_envs = n_envs
        self.task_rep = task_rep
        self.use_task_rep = use_task_rep
        self.task_rep_dim = task_rep_dim
        self.obs_dtype = obs_dtype
        self.vec_env_cls = vec_env_cls
        self.env_kwargs = env_kwargs
        # the task registry: task id -> TaskInfo (saved); sources keep their z for good
        self.task_registry: dict[str, TaskInfo] = {}
        # one seed for the source z basis, drawn once even without a seed, so later sources stay orthogonal
        self.z_seed = seed if seed is not None else int(np.random.SeedSequence().entropy % (2**32))
        self.model_layout: EntityLayout | None = None
        self.current_task: str | None = None

    # -- task registry ---------------------------------------------------------------------------
    def _make_vec_env(self, env: Any, n_envs: int | None = None, seed: int | None = None) -> VecEnv:
        return make_task_vec_env(
            env,
            n_envs=n_envs or self.n_envs,
            seed=seed,
            vec_env_cls=self.vec_env_cls,
            env_kwargs=self.env_kwargs,
            verbose=self.verbose,
        )

    def _check_layout(self, layout: EntityLayout, task_id: str) -> None:
        """The first task's layout builds the networks; every later task must fit them."""
        if self.model_layout is None:
            self.model_layout = layout
        else:
            check_task_layout(self.model_layout, layout, task_id)

    def _new_source(self, task_id: str, layout: EntityLayout) -> TaskInfo:
        index = sum(info.is_source for info in self.task_registry.values())
        return TaskInfo(task_id, layout, source_representation(index, self.task_rep_dim, self.z_seed), is_source=True)

    @property
    def task_ids(self) -> list[str]:
        return list(self.task_registry)

    @property
    def source_task_ids(self) -> list[str]:
        return [k for k, info in self.task_registry.items() if info.is_source]

    def get_task(self, task_id: str) -> TaskInfo:
        """The registry entry of ``task_id`` (KeyError naming the known tasks if unknown)."""
        return registered_task(self.task_registry, task_id)

    def register_task(
        self, task_id: str, z: np.ndarray, layout: EntityLayout | None = None, episode_limit: int | None = None
    ) -> TaskInfo:
        """Register (or update) a non-source task with its representation z (used by ``adapt``)."""
        z = np.asarray(z, dtype=np.float32).reshape(-1)
        if z.shape != (self.task_rep_dim,):
            raise ValueError(f"z must have shape ({self.task_rep_dim},) (task_rep_dim), got {z.shape}")
        check_finite_array(z, f"z of task {task_id!r}")
        old = self.task_registry.get(task_id)
        if old is not None and old.is_source:
            raise ValueError(f"task {task_id!r} is a source task; its z is fixed")
        if layout is None and old is None:
            raise ValueError(f"task {task_id!r} is new: give its layout")
        layout = layout or old.layout
        self._check_layout(layout, task_id)
        info = TaskInfo(task_id, layout, z, is_source=False, episode_limit=episode_limit or (old and old.episode_limit))
        self.task_registry[task_id] = info
        return info

    def set_task(self, task_id: str) -> None:
        """Make ``predict`` use ``task_id`` when the observation alone does not say which task it is."""
        self.get_task(task_id)
        self.current_task = task_id

    def task_z(self, task_id: str) -> np.ndarray:
        """The z fed to the policy on ``task_id`` (zeros for non-source tasks with ``task_rep="zero"``)."""
        info = self.get_task(task_id)
        if self.task_rep == "zero" and not info.is_source:
            return np.zeros(self.task_rep_dim, dtype=np.float32)
        return info.z

    def _z_tensor(self, z: np.ndarray | None, batch: int) -> th.Tensor | None:
        if not self.use_task_rep:
            return None
        return th.as_tensor(np.asarray(z, dtype=np.float32), device=self.device).reshape(1, -1).expand(batch, -1)

    # -- acting ----------------------------------------------------------------------------------
    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        task_id: str | None = None,
        z: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Team actions for a TeamEnv observation (single ``[n_agents, ...]`` or batched ``[N, n_agents, ...]``).

        Actions respect ``action_mask``. ``state`` is the recurrent state ``[N, n_agents, state_dim]``
        (the GRU state, then the previous action with ``last_action``) returned by the previous call
        (None at the start); ``episode_start`` resets it per env. The task's z
        comes from the registry (``task_id``, or the task the observation shape identifies, or
        ``set_task``); ``z`` overrides it. ``deterministic=False`` explores with
        ``exploration_final_eps``.

        :return: ``(actions [n_agents] or [N, n_agents], next recurrent state [N, n_agents, state_dim])``
        """
        if not isinstance(observation, dict) or "obs" not in observation or "action_mask" not in observation:
            raise ValueError(
                f"expected a TeamEnv observation dict with keys 'obs' and 'action_mask', got {type(observation).__name__}"
            )
        obs = np.asarray(observation["obs"], dtype=np.float32)
        if obs.ndim not in (2, 3):
            raise ValueError(f"observation 'obs' must be [n_agents, obs_dim] or [N, n_agents, obs_dim], got shape {obs.shape}")
        info = resolve_task(self.task_registry, self.current_task, obs.shape, task_id)
        layout = info.layout
        if obs.shape[-2:] != (layout.n_agents, layout.obs_dim):
            raise ValueError(
                f"observation 'obs' has shape {obs.shape} but task {info.task_id!r} expects "
                f"[..., {layout.n_agents}, {layout.obs_dim}]"
            )
        teams = obs.reshape(-1, layout.n_agents, layout.obs_dim)
        mask = checked_mask(teams, observation["action_mask"], layout, info.task_id)
        z_used = self.task_z(info.task_id) if z is None else checked_z(z, self.task_rep_dim)
        actions, next_state = self._act(teams, mask, state, episode_start, deterministic, layout, z_used)
        return (actions if obs.ndim == 3 else actions[0]), next_state

    @with_torch_threads
    def evaluate(
        self,
        env: Any,
        n_episodes: int = 32,
        deterministic: bool = True,
        task_id: str | None = None,
        z: np.ndarray | None = None,
        n_envs: int | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        """Run ``n_episodes`` episodes of a task (or each of a list of tasks) with the policy.

        :param env: a task (id, TeamEnv, ParallelEnv, VecEnv) or a list of them.
        :param n_episodes: episodes per task.
        :param deterministic: greedy actions (else epsilon-greedy with ``exploration_final_eps``).
        :param task_id: registry entry to use (default: the env's own task id).
        :param z: representation to feed instead of the registry's.
        :param n_envs: parallel copies (default ``min(n_episodes, 8)``, 1 for an env instance that cannot be copied;
            ignored for a VecEnv).
        :param seed: seed of the evaluation envs.
        :return: ``{"success_rate", "mean_return", "std_return", "mean_length", "n_episodes"}``; for a list,
            ``{"per_task": {id: that dict}, "success_rate", "mean_return", "mean_length"}`` (means over tasks).
        """
        check_int(n_episodes, "n_episodes", low=1, what="episodes per task")
        if n_envs is not None:
            check_int(n_envs, "n_envs", low=1, what="parallel copies")
        if not isinstance(env, (list, tuple)):
            return self._evaluate_task(env, n_episodes, deterministic, task_id, z, n_envs, seed)
        per_task = {}
        for k, task in enumerate(env):
            result = self._evaluate_task(
                task, n_episodes, deterministic, None, z, n_envs, None if seed is None else seed + k
            )
            per_task[result.pop("task_id")] = result
        keys = ("success_rate", "mean_return", "mean_length")
        return {"per_task": per_task, **{k: float(np.mean([r[k] for r in per_task.values()])) for k in keys}}

    def _act(
        self,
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
            state = checked_state(state, n, layout, self.policy.agent_net)
        hidden = hidden_from_state(state, n, layout.n_agents, self.policy.agent_net.state_dim, episode_start, self.device)
        actions, hidden = self.policy.act(
            th.as_tensor(obs, dtype=th.float32, device=self.device),
            th.as_tensor(mask, device=self.device),
            layout,
            self._z_tensor(z, n),
            hidden,
            epsilon=0.0 if deterministic else self.exploration_final_eps,
            rng=self._rng,
        )
        return actions, hidden.view(n, layout.n_agents, -1).cpu().numpy()

    def _evaluate_task(
        self,
        env: Any,
        n_episodes: int,
        deterministic: bool,
        task_id: str | None,
        z: np.ndarray | None,
        n_envs: int | None,
        seed: int | None,
    ) -> dict[str, Any]:
        """:meth:`evaluate` on one task: its success rate, returns and lengths over ``n_episodes``."""
        owned = not isinstance(env, VecEnv)
        # an env instance gets copies when it can be rebuilt, else it runs alone
        vec_env = self._make_vec_env(env, n_envs=n_envs or min(n_episodes, 8), seed=seed)
        try:
            task_id = task_id or task_id_of(env, vec_env, default="")
            if z is None and not self.use_task_rep and task_id not in self.task_registry:
                # without task representations any task of the family runs as it is: z is never read
                z = np.zeros(self.task_rep_dim, dtype=np.float32)
            if z is None:
                self.get_task(task_id)
            else:
                task_id = task_id or None
            returns, lengths, successes = self._run_episodes(vec_env, n_episodes, deterministic, task_id, z)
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

    def _run_episodes(
        self, vec_env: VecEnv, n_episodes: int, deterministic: bool, task_id: str | None, z: np.ndarray | None
    ) -> tuple[list[float], list[int], list[float]]:
        """Run ``n_episodes`` episodes (spread evenly over the copies); their returns, lengths and successes."""
        layout = get_layout(vec_env)
        if task_id in self.task_registry:
            layout.check_compatible(self.model_layout, name=f"task {task_id!r}", other_name="the model")
        elif z is None:
            raise KeyError(f"unknown task {task_id!r}; known tasks: {self.task_ids}: pass z= or register it")
        else:
            # evaluating an arbitrary env with a given z: register-free, layout from the env
            self._check_layout(layout, task_id or "env")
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
                actions, state = self.predict(obs, state, starts, deterministic, task_id=task_id, z=z)
            else:  # an env outside the registry: the given z and the env's own layout
                obs_array = np.asarray(obs["obs"], dtype=np.float32)
                mask = checked_mask(obs_array, obs["action_mask"], layout, None)
                actions, state = self._act(
                    obs_array, mask, state, starts, deterministic, layout, checked_z(z, self.task_rep_dim)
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

    # -- saving ----------------------------------------------------------------------------------
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_runners", "_rng", "checkpoint_extra", "resumed_without_buffers"]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the model in SB3's zip format with this package's fields as plain JSON data (no pickle;
        :mod:`sb3_mattar.mattar.saving` says how SB3's own fields are kept readable for SB3's tools).

        A path is written atomically: to a temporary file in the same folder, then moved into place,
        so a process killed mid-save leaves the previous file whole.

        :param path: file (``.zip`` added when it has no suffix, as SB3 does) or file-like object (written directly).
        :param exclude: attributes not to save, besides the default ones.
        :param include: attributes to save even though they are excluded by default.
        """
        excluded = (set(exclude or ()) | set(self._excluded_save_params())) - set(include or ())
        state_dicts, torch_variables = self._get_torch_save_params()
        excluded |= {name.split(".")[0] for name in state_dicts + torch_variables}
        data = encode_save_data(self, {k: v for k, v in self.__dict__.items() if k not in excluded})
        if not isinstance(path, (str, pathlib.Path)):
            save_to_zip_file(path, data=data, params=self.get_parameters(), pytorch_variables={})
            return
        with atomic_path(model_save_path(path)) as tmp, open(tmp, "wb") as file:
            save_to_zip_file(file, data=data, params=self.get_parameters(), pytorch_variables={})

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfTeam],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        allow_pickle: bool = False,
        **kwargs: Any,
    ) -> SelfTeam:
        """Load a model without unpickling anything; ``env`` (one task or a list, any team size of the
        family) makes it trainable again.

        SB3's fields that its loader would unpickle (``policy_class``, the spaces, ``lr_schedule``...)
        are rebuilt from the plain data saved beside them; a file with any other pickled field is
        refused (:class:`~sb3_mattar.mattar.saving.UnsafeModelFileError`, naming the fields) unless
        ``custom_objects`` gives their values or ``allow_pickle=True`` says the file is trusted. Weights are read with
        ``torch.load(weights_only=True)`` (a member it refuses raises ``UnsafeModelFileError`` naming it);
        the hyperparameters are validated. Temporary files that killed saves left next to ``path`` are removed.

        :param path: the model file (or a file-like object).
        :param env: the training tasks to train on further (None: prediction, evaluation, adapt).
        :param device: torch device.
        :param custom_objects: values that replace fields of the file (never unpickled).
        :param print_system_info: print the saving and current systems' versions.
        :param force_reset: unused (a loaded model always starts new episodes).
        :param allow_pickle: unpickle the fields that have no plain form; only for files you trust.
        :param kwargs: attributes to set on the loaded model (as SB3's ``load``).
        """
        if isinstance(path, (str, pathlib.Path)):
            # what killed saves left next to the file (SB3 reads path, else path + ".zip")
            remove_stale_temps(path)
            remove_stale_temps(f"{path}.zip")
        safe_objects = safe_load_arguments(cls, path, custom_objects, allow_pickle, kwargs)
        try:
            model = super().load(
                path, env=None, device=device, custom_objects=safe_objects, print_system_info=print_system_info, **kwargs
            )
        except pickle.UnpicklingError as e:
            # torch's message advises weights_only=False, the one wrong thing to do with an unknown file
            raise unsafe_weights_error(path, e) from None
        model.__dict__.pop(PLAIN_KEY, None)
        model._after_load()
        if env is not None:
            model.set_env(env)
        return model

    def _after_load(self) -> None:
        """Reset what is never saved (the training tasks' envs and buffers)."""
        self._runners = {}
