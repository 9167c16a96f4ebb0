"""Multi-task value decomposition: one population-invariant team policy trained on several tasks at once.

The learner under :class:`~sb3_mattar.MATTAR` (docs/design.md): every training task has its own
VecEnv, episode buffer and representation z (a :class:`~sb3_mattar.mattar.task_registry.TaskInfo`);
tasks are visited round-robin, one rollout of ``n_envs`` episodes at a time
(:meth:`MultiTaskValueDecomposition.collect_rollout`), each followed by double-Q TD updates
(:meth:`MultiTaskValueDecomposition.train`, :func:`~sb3_mattar.mattar.losses.team_td_loss`).
How z is *learned* is MATTAR's part; here z is given.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutReturn, Schedule
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.progress import ProgressLinesCallback, is_terminal
from sb3_mattar.common.tasks import get_layout, task_episode_limit, task_id_of
from sb3_mattar.common.team_env import TaskContractError
from sb3_mattar.common.utils import with_torch_threads
from sb3_mattar.common.validation import NonFiniteError, check_int, check_mask, mask_values_ok
from sb3_mattar.mattar.base import TeamAlgorithm
from sb3_mattar.mattar.buffers import EpisodeBatch, EpisodeBuffer, concat_batches, warn_if_buffers_exceed_memory
from sb3_mattar.mattar.hyperparameters import validate_learner
from sb3_mattar.mattar.losses import check_update, team_td_loss
from sb3_mattar.mattar.optimizers import TaskOptimizers
from sb3_mattar.mattar.policies import PINPolicy
from sb3_mattar.mattar.resumable import Resumable
from sb3_mattar.mattar.rollout import TaskRunner, group_by_layout, store_step
from sb3_mattar.mattar.task_registry import source_representation

SelfLearner = TypeVar("SelfLearner", bound="MultiTaskValueDecomposition")


class MultiTaskValueDecomposition(TeamAlgorithm, Resumable):
    """Value decomposition (QMIX with a population-invariant network, :class:`PINPolicy`) on several tasks.

    Each source task is conditioned on its fixed representation z (the rows of one orthonormal
    basis). One rollout collects ``n_envs`` episodes of one task, then ``gradient_steps`` updates
    per collected episode follow. With ``update_schedule="per_task"`` (the authors' loop) each is a
    double-Q TD update on ``batch_size`` episodes of the task just collected; ``"summed"`` sums a
    batch of every source per update. Time limits are not terminal: a truncated episode bootstraps.

    Defaults follow pymarl's QMIX: gamma 0.99, batch 32 episodes, buffer 5000 episodes, lr 5e-4
    (Adam, as EPyMARL; pymarl's RMSprop: ``policy_kwargs=dict(optimizer_class=th.optim.RMSprop)``),
    grad-norm clip 10, target update every 200 episodes (over all tasks), epsilon 1.0 -> 0.05 over
    50k steps, 8 envs per task; agents read their previous action and a 4-bit index of themselves
    (``policy_kwargs``: ``last_action``, ``agent_id_bits``).

    :param policy: ``"PINPolicy"`` or a policy class.
    :param env: the source task(s): one env id / TeamEnv / PettingZoo ParallelEnv / VecEnv, or a list.
    :param learning_rate: learning rate (constant or schedule of the remaining progress).
    :param buffer_size: episodes kept per task.
    :param batch_size: episodes sampled per task per update.
    :param batch_agents: if given, caps a batch's agent-episodes: a task with n agents samples
        ``min(batch_size, max(1, batch_agents // n))`` episodes. With 128 and batch 32, a 9-agent
        update (14 episodes) costs about what a 4-agent one does instead of 3-5x.
    :param gamma: discount factor.
    :param target_update_interval: episodes between hard target network updates: of each task with
        ``target_update_schedule="per_task"`` (a sync every ``interval * n_tasks`` episodes), of all with ``"global"``.
    :param exploration_initial_eps: initial epsilon of epsilon-greedy.
    :param exploration_final_eps: final epsilon.
    :param exploration_steps: env steps of the linear epsilon decay: each task's own steps with
        ``exploration_schedule="per_task"``, the steps of all tasks together with ``"global"``.
    :param max_grad_norm: gradient norm clip.
    :param gradient_steps: gradient steps per collected episode, or per env step with ``update_unit="step"``
        (may be fractional, e.g. 0.25, or 0.01 for one update per 100 env steps).
    :param update_unit: what ``gradient_steps`` counts: ``"episode"`` (the authors' one update per episode) or
        ``"step"`` (env steps: a task whose solved episodes last a few steps then buys no more updates than one with
        long episodes).
    :param update_schedule: ``"per_task"`` or ``"summed"`` (see above).
    :param task_order: ``"round_robin"`` (the tasks in their order, round after round) or ``"shuffled"`` (each round
        visits every task once in a new random order, as the authors' loop does).
    :param exploration_schedule: ``"per_task"`` (epsilon anneals over each task's own steps) or ``"global"``.
    :param target_update_schedule: ``"per_task"`` or ``"global"`` (the authors': over all tasks).
    :param optimizer_state: ``"shared"`` (one optimizer) or ``"per_task"``: each task's updates keep their own
        moments (:mod:`~sb3_mattar.mattar.optimizers`; needs ``update_schedule="per_task"``).
    :param td_lambda: lambda of the TD(lambda) targets (0: pymarl's 1-step double-Q targets). 0.8 spreads a
        sparse success reward back along an episode in one update (docs/results.md, "Deviations from the paper").
    :param timeout_as_terminal: store the step that reaches the time limit as terminal (its target is its reward
        alone), as the authors' pymarl runner does; False (the correct MDP) bootstraps it as a truncation.
    :param sources: more source tasks, trained on besides ``env`` (rl-zoo passes ``env`` itself and
        the YAML lists the other sources here).
    :param _init_setup_model: whether to build the networks at creation.

    The other parameters (``n_envs``, ``task_rep``, ``use_task_rep``, ``task_rep_dim``, ``obs_dtype``,
    ``vec_env_cls``, ``env_kwargs``, ``policy_kwargs``, ``stats_window_size``, ``tensorboard_log``,
    ``verbose``, ``seed``, ``device``, ``n_threads``) are those of :class:`~sb3_mattar.mattar.base.TeamAlgorithm`.
    """

    def __init__(
        self,
        policy: str | type[PINPolicy],
        env: GymEnv | str | Sequence[GymEnv | str] | None,
        learning_rate: float | Schedule = 5e-4,
        buffer_size: int = 5000,
        batch_size: int = 32,
        batch_agents: int | None = None,
        gamma: float = 0.99,
        target_update_interval: int = 200,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        exploration_steps: int = 50_000,
        max_grad_norm: float = 10.0,
        gradient_steps: float = 1.0,
        update_unit: str = "episode",
        update_schedule: str = "per_task",
        task_order: str = "round_robin",
        exploration_schedule: str = "per_task",
        target_update_schedule: str = "global",
        optimizer_state: str = "shared",
        td_lambda: float = 0.8,
        timeout_as_terminal: bool = False,
        n_envs: int = 8,
        task_rep: str = "learned",
        use_task_rep: bool = True,
        task_rep_dim: int = 32,
        sources: Sequence[GymEnv | str] | None = None,
        obs_dtype: str = "float32",
        vec_env_cls: type[VecEnv] | None = None,
        env_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        n_threads: int | None = 1,
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            learning_rate,
            exploration_final_eps,
            n_envs,
            task_rep,
            use_task_rep,
            task_rep_dim,
            obs_dtype,
            vec_env_cls,
            env_kwargs,
            policy_kwargs,
            stats_window_size,
            tensorboard_log,
            verbose,
            seed,
            device,
            n_threads,
        )
        self.buffer_size = buffer_size
        self.batch_size = batch_size
        self.batch_agents = batch_agents
        self.gamma = gamma
        self.target_update_interval = target_update_interval
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_steps = exploration_steps
        self.exploration_rate = exploration_initial_eps
        self.max_grad_norm = max_grad_norm
        self.gradient_steps = gradient_steps
        self.update_unit = update_unit
        self.update_schedule = update_schedule
        self.task_order = task_order
        self.exploration_schedule = exploration_schedule
        self.target_update_schedule = target_update_schedule
        self.optimizer_state = optimizer_state
        self.task_optimizers: TaskOptimizers | None = None
        self.td_lambda = float(td_lambda)
        self.timeout_as_terminal = timeout_as_terminal
        self._episodes_since_target_update = 0
        self._gradient_step_debt = 0.0
        self._rollout_index = 0
        self._runners: dict[str, TaskRunner] = {}
        self._timesteps_per_task: int | None = None  # learn()'s budget of each task, while it runs
        # what save_checkpoint(extra=...) stored, after load_checkpoint
        self.checkpoint_extra: dict[str, Any] | None = None
        # after load_checkpoint: whether the checkpoint was a warm start without buffers
        self.resumed_without_buffers = False
        self._validate_hyperparameters()

        if env is not None:
            self._set_training_tasks([*(env if isinstance(env, (list, tuple)) else [env]), *(sources or [])])
        elif _init_setup_model:
            raise ValueError(f"{type(self).__name__} needs at least one source task (env=...)")
        if _init_setup_model:
            self._setup_model()

    def _validate_hyperparameters(self) -> None:
        """Check every hyperparameter (a ValueError names it, its range and the value); also on load."""
        validate_learner(self)

    # -- setup ---------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        self._validate_hyperparameters()
        if self.model_layout is None:
            raise ValueError(f"{type(self).__name__} has no task: give it source tasks (env=...) before building it")
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self._rng = np.random.default_rng(self.seed)
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            layout=self.model_layout,
            task_rep_dim=self.task_rep_dim,
            use_task_rep=self.use_task_rep,
            **self.policy_kwargs,
        ).to(self.device)
        if self.optimizer_state == "per_task":
            self.task_optimizers = TaskOptimizers(lambda: self.policy.make_optimizer(self.lr_schedule(1)))

    def set_random_seed(self, seed: int | None = None) -> None:
        if seed is None:
            return
        super().set_random_seed(seed)
        self._rng = np.random.default_rng(seed)
        self._seed_task_envs(seed)

    def _seed_task_envs(self, seed: int) -> None:
        # task k's copies get seeds from seed + 1000 k: tasks never share an episode stream
        for k, runner in enumerate(self._runners.values()):
            runner.vec_env.seed(_task_seed(seed, k))

    def _set_training_tasks(self, env: Any) -> None:
        """Make ``env`` (one task or a list) the tasks trained on: register them, build VecEnvs and buffers.

        A task id already registered keeps its z (a source, or a task adapted earlier: fine-tuning
        with z fixed). A new id becomes a source with the next orthonormal z.
        """
        envs = list(env) if isinstance(env, (list, tuple)) else [env]
        if not envs:
            raise ValueError("need at least one source task, got an empty list")
        source_representation(len(envs) - 1, self.task_rep_dim, self.z_seed)  # fails early when m is too small
        runners: dict[str, TaskRunner] = {}
        for k, task in enumerate(envs):
            vec_env = self._make_vec_env(task, seed=None if self.seed is None else _task_seed(self.seed, k))
            task_id = task_id_of(task, vec_env, default=f"task-{len(self.task_registry) + k}")
            if task_id in runners:
                raise ValueError(f"task {task_id!r} appears twice among the training tasks")
            layout = get_layout(vec_env)
            self._check_layout(layout, task_id)
            info = self.task_registry.get(task_id) or self._new_source(task_id, layout)
            info.layout, info.episode_limit = layout, task_episode_limit(vec_env)
            self.task_registry[task_id] = info
            buffer = EpisodeBuffer(
                layout, info.episode_limit, self.buffer_size, vec_env.num_envs, np.dtype(self.obs_dtype), task_id=task_id
            )
            runners[task_id] = TaskRunner(info, vec_env, buffer, self._stats_window_size)
            runners[task_id].source = task
        self._runners = runners
        warn_if_buffers_exceed_memory([runner.buffer for runner in runners.values()])
        first = next(iter(runners.values()))
        self.env = first.vec_env
        self.n_envs = first.vec_env.num_envs
        if getattr(self, "observation_space", None) is None:
            self.observation_space = first.vec_env.observation_space
            self.action_space = first.vec_env.action_space
        if self.current_task is None:
            self.current_task = first.info.task_id
        self._last_obs = None

    # -- training tasks --------------------------------------------------------------------------

    @property
    def training_task_ids(self) -> list[str]:
        """The tasks ``learn()`` collects from (those with a VecEnv and buffer now)."""
        return list(self._runners)

    def get_task_env(self, task_id: str) -> VecEnv:
        return self._runner(task_id).vec_env

    def get_task_buffer(self, task_id: str) -> EpisodeBuffer:
        return self._runner(task_id).buffer

    def _runner(self, task_id: str) -> TaskRunner:
        if task_id not in self._runners:
            raise KeyError(f"task {task_id!r} has no VecEnv/buffer in this model; training tasks: {self.training_task_ids}")
        return self._runners[task_id]

    # -- learning ------------------------------------------------------------------------------
    def _epsilon(self, runner: TaskRunner) -> float:
        """Epsilon of the linear decay, after this task's own steps (``"per_task"``) or all steps."""
        steps = runner.n_steps if self.exploration_schedule == "per_task" else self.num_timesteps
        frac = min(1.0, steps / max(1, self.exploration_steps))
        start = self._initial_epsilon(runner.info.task_id)
        return start + frac * (self.exploration_final_eps - start)

    def _initial_epsilon(self, task_id: str) -> float:
        """Where ``task_id``'s epsilon decay starts (MATTAR starts an adapted task elsewhere)."""
        return self.exploration_initial_eps

    @with_torch_threads
    def learn(
        self: SelfLearner,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MATTAR",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        env: Any = None,
        timesteps_per_task: int | None = None,
    ) -> SelfLearner:
        """Train the policy on the training tasks for ``total_timesteps`` env steps (over all tasks).

        With ``timesteps_per_task`` each task also has a budget of its own, as in the authors' multi-task loop
        (2M env steps per source task in the paper): a task stops collecting and learning once its own step
        count (:attr:`task_timesteps`, counted since it became a training task, across resumes) reaches it,
        while the others go on; training ends when every task has its budget or ``total_timesteps`` is reached.

        On a KeyboardInterrupt the running episodes are dropped, the model is left consistent (it
        can be saved and trained further) and the interrupt is re-raised.

        :param total_timesteps: env steps to collect (each vectorised step counts ``n_envs``).
        :param callback: SB3 callback(s), called after every vectorised env step.
        :param log_interval: log every ``log_interval`` rollouts (one rollout = ``n_envs`` episodes of one task).
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: reset the step counter (and the envs).
        :param progress_bar: show SB3's progress bar.
        :param env: train on these tasks from now on (see :meth:`set_env`; e.g. fine-tuning an adapted
            task with its z fixed).
        :param timesteps_per_task: env steps each training task collects in all (None: no budget per task).
        """
        check_int(total_timesteps, "total_timesteps", low=0, what="env steps to collect")
        if timesteps_per_task is not None:
            check_int(timesteps_per_task, "timesteps_per_task", low=1, what="env steps of each training task")
        if env is not None:
            self.set_env(env)
        if not self._runners:
            raise ValueError("no training task: pass env= to load(), or call set_env(), before learn()")
        last_obs = self._last_obs
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        # SB3's _setup_learn resets the first env when it starts afresh: that reset is task 0's first observation
        self._start_episodes(force=reset_num_timesteps, first_obs=None if self._last_obs is last_obs else self._last_obs)
        callback.on_training_start(locals(), globals())
        runners = list(self._runners.values())
        self._timesteps_per_task = timesteps_per_task
        try:
            while self.num_timesteps < total_timesteps:
                runner = self._next_runner(runners)
                if runner is None:  # every task has collected its own budget
                    break
                rollout = self.collect_rollout(runner, callback)
                if not rollout.continue_training:
                    break
                # counted once complete: at a rollout start every counter describes finished work (checkpoints)
                self._rollout_index += 1
                # SB3's remaining progress (1 -> 0) drives the learning-rate schedule; a rollout ends past
                # total_timesteps (it finishes its episodes), so clamp: a negative rate would ascend
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                if timesteps_per_task is not None:  # the tighter of the two budgets sets the pace
                    done = sum(min(r.n_steps, timesteps_per_task) for r in runners) / (timesteps_per_task * len(runners))
                    self._current_progress_remaining = min(self._current_progress_remaining, 1.0 - done)
                self._current_progress_remaining = max(0.0, self._current_progress_remaining)
                self._after_rollout(rollout, runner)
                if log_interval and self._rollout_index % log_interval == 0:
                    self.dump_logs()
        except (KeyboardInterrupt, NonFiniteError, TaskContractError):
            # an interrupted step may have left an env half-stepped, a bad one was not stored: restart all running episodes
            for runner in runners:
                runner.last_obs = None
            self._last_obs = None
            callback.on_training_end()
            raise
        finally:
            self._timesteps_per_task = None
        callback.on_training_end()
        return self

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's callbacks; off a terminal (a file, a CI log) the progress bar is a plain line every few seconds."""
        if not progress_bar or is_terminal():
            return super()._init_callback(callback, progress_bar)
        if callback is None:
            given = []
        elif isinstance(callback, list):
            given = callback
        else:
            given = [callback if isinstance(callback, BaseCallback) else ConvertCallback(callback)]
        return super()._init_callback([*given, ProgressLinesCallback("env steps (all tasks)")], progress_bar=False)

    def _next_runner(self, runners: list[TaskRunner]) -> TaskRunner | None:
        """The next task of the round that still has steps of its budget left (None: none has)."""
        for _ in range(len(runners)):
            runner = runners[self._task_position(self._rollout_index, len(runners))]
            if not self._has_budget(runner):
                self._rollout_index += 1  # its turn passes to the next task
                continue
            return runner
        return None

    def _task_position(self, rollout_index: int, n_tasks: int) -> int:
        """Which task rollout ``rollout_index`` visits: in order, or in the shuffled order of its round. The order
        of a round is a function of the seed and the round alone, so a resumed run visits the tasks as before."""
        round_index, k = divmod(rollout_index, n_tasks)
        if self.task_order == "round_robin":
            return k
        return int(np.random.default_rng([self.seed or 0, round_index]).permutation(n_tasks)[k])

    def _has_budget(self, runner: TaskRunner) -> bool:
        return self._timesteps_per_task is None or runner.n_steps < self._timesteps_per_task

    @property
    def task_timesteps(self) -> dict[str, int]:
        """Env steps each training task has collected since it became one (its epsilon and its budget count them)."""
        return {task_id: runner.n_steps for task_id, runner in self._runners.items()}

    @property
    def task_updates(self) -> dict[str, int]:
        """Gradient updates each training task's batches took part in."""
        return {task_id: runner.n_updates for task_id, runner in self._runners.items()}

    def collect_rollout(self, runner: TaskRunner, callback: BaseCallback) -> RolloutReturn:
        """Step one task's VecEnv until ``n_envs`` episodes end, storing the steps in its buffer.

        Counts ``num_timesteps`` per step (callbacks read it) and calls ``callback.on_step`` after every
        vectorised step; ``continue_training`` is False when a callback stopped training.

        :param runner: the task to collect from.
        :param callback: SB3 callback(s).
        :return: SB3's ``RolloutReturn`` (env steps, finished episodes, whether to go on).
        """
        vec_env, buffer, layout = runner.vec_env, runner.buffer, runner.info.layout
        n_envs, n_agents = vec_env.num_envs, layout.n_agents
        z = self._z_tensor(self.task_z(runner.info.task_id), n_envs)
        self.policy.set_training_mode(False)
        callback.on_rollout_start()
        finished, steps = 0, 0
        while finished < n_envs:
            obs = runner.last_obs
            self.exploration_rate = self._epsilon(runner)
            actions, runner.hidden = self.policy.act(
                *self.policy.obs_to_tensors(obs, self.device), layout, z, runner.hidden, self.exploration_rate, self._rng
            )
            new_obs, rewards, dones, infos = vec_env.step(actions)
            if runner.check_masks and not mask_values_ok(new_obs["action_mask"]):
                check_mask(new_obs["action_mask"], f"task {runner.info.task_id!r}: action_mask", exc=TaskContractError)
            self.num_timesteps += n_envs
            runner.n_steps += n_envs
            steps += 1
            done_idx = np.flatnonzero(dones)
            store_step(buffer, actions, rewards, new_obs, infos, done_idx, self.timeout_as_terminal)
            if done_idx.size:
                # a finished copy starts its next episode with a zero GRU state
                runner.hidden.view(1, n_envs, n_agents, -1)[:, done_idx] = 0.0
                finished += done_idx.size
                self._episode_num += done_idx.size
                runner.record_episodes(infos, done_idx)
            self._update_info_buffer(infos, dones)
            runner.last_obs = new_obs
            self._last_obs = new_obs
            callback.update_locals(locals())
            if not callback.on_step():
                callback.on_rollout_end()
                return RolloutReturn(steps * n_envs, finished, continue_training=False)
        callback.on_rollout_end()
        return RolloutReturn(steps * n_envs, finished, continue_training=True)

    def _start_episodes(self, force: bool, first_obs: dict[str, np.ndarray] | None = None) -> None:
        """New episodes on every task that has none running (all of them with ``force``)."""
        for k, runner in enumerate(self._runners.values()):
            if force or runner.last_obs is None:
                runner.start_episodes(self.policy, first_obs if k == 0 else None)
        self._last_obs = next(iter(self._runners.values())).last_obs

    def _after_rollout(self, rollout: RolloutReturn, runner: TaskRunner) -> None:
        """Gradient steps owed for a rollout of ``runner``'s task (per episode or env step), then the target updates."""
        n_episodes = rollout.n_episodes
        # which buffers feed the updates: the task just collected, or every source
        if self.update_schedule == "per_task":
            learners = [runner]
        else:  # a task that has its budget has stopped learning too
            learners = [r for r in self._runners.values() if self._has_budget(r) or r is runner]
        task_ids = [r.info.task_id for r in learners]
        # training starts once a buffer holds a batch; episodes before that owe no updates
        if any(r.buffer.can_sample(self.task_batch_size(r.info.task_id)) for r in learners):
            collected = n_episodes if self.update_unit == "episode" else rollout.episode_timesteps
            self._gradient_step_debt += collected * self.gradient_steps
            n_steps = int(self._gradient_step_debt)
            if n_steps > 0:
                self._gradient_step_debt -= n_steps
                self.train(n_steps, task_ids=task_ids)
        # per task: each task's value fits ``target_update_interval`` of its own updates between syncs
        interval = self.target_update_interval * (len(self._runners) if self.target_update_schedule == "per_task" else 1)
        self._episodes_since_target_update += n_episodes
        if self._episodes_since_target_update >= interval:
            self._episodes_since_target_update %= interval
            self.policy.update_target()

    def task_batch_size(self, task_id: str) -> int:
        """Episodes of ``task_id`` in one update: ``batch_size``, capped by ``batch_agents`` over its team size."""
        if self.batch_agents is None:
            return self.batch_size
        return min(self.batch_size, max(1, self.batch_agents // self._runner(task_id).info.layout.n_agents))

    def train(self, gradient_steps: int, batch_size: int | None = None, task_ids: Sequence[str] | None = None) -> None:
        """``gradient_steps`` updates; each sums the TD losses of a batch from each of the tasks' buffers.

        Tasks that share an entity layout (e.g. the eight Navigation goals) go through the networks
        as one batch, each sample with its own task's z: the same loss, far fewer small ops.

        :param gradient_steps: number of updates.
        :param batch_size: episodes per task per update (default: :meth:`task_batch_size` of each task).
        :param task_ids: the tasks whose buffers feed every update (default: every training task).
        """
        check_int(gradient_steps, "gradient_steps", low=0, what="updates to run")
        if batch_size is not None:
            check_int(batch_size, "batch_size", low=1)
        self.policy.set_training_mode(True)
        optimizer = self._optimizer(task_ids)
        self._update_learning_rate(optimizer)
        chosen = self._runners.values() if task_ids is None else [self._runner(k) for k in task_ids]
        sizes = {r.info.task_id: batch_size or self.task_batch_size(r.info.task_id) for r in chosen}
        groups = group_by_layout([r for r in chosen if r.buffer.can_sample(sizes[r.info.task_id])])
        if not groups:  # no buffer holds a batch yet: nothing to learn from
            return
        # tasks of one group share a layout, hence a team size and a batch size
        group_sizes = [sizes[group[0].info.task_id] for group in groups]
        z_groups = [self._group_z(group, n) for group, n in zip(groups, group_sizes, strict=True)]
        params = self.policy.online_parameters()
        group_tasks = [[r.info.task_id for r in group] for group in groups]  # named if an update is not finite
        losses, q_taken = [], []
        for k in range(gradient_steps):
            loss = th.zeros((), device=self.device)
            group_losses = []
            for group, z, n in zip(groups, z_groups, group_sizes, strict=True):
                batch = concat_batches([runner.buffer.sample(n, self._rng) for runner in group])
                group_loss, q_mean = self._td_loss(batch, group[0].info.layout, z, n_tasks=len(group))
                loss = loss + group_loss
                group_losses.append(group_loss)
                q_taken.append(q_mean)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            # before the step: a non-finite loss or gradient never reaches the parameters
            check_update(optimizer, loss, grad_norm, group_losses, group_tasks, self._n_updates + k + 1)
            optimizer.step()
            losses.append(loss.detach())
        self._n_updates += gradient_steps
        for group in groups:
            for runner in group:
                runner.n_updates += gradient_steps
        # one sync per train() call, not per update
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", th.stack(losses).mean().item())
        self.logger.record("train/q_taken_mean", th.stack(q_taken).mean().item())

    def _optimizer(self, task_ids: Sequence[str] | None) -> th.optim.Optimizer:
        """The policy's optimizer, or with ``optimizer_state="per_task"`` the one of the single task updated."""
        if self.task_optimizers is None:
            return self.policy.optimizer
        if task_ids is None or len(task_ids) != 1:
            raise ValueError(f"optimizer_state='per_task' updates one task at a time, got task_ids={task_ids}")
        return self.task_optimizers.get(task_ids[0])

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return state_dicts + (["task_optimizers"] if self.task_optimizers is not None else []), variables

    def _group_z(self, group: list[TaskRunner], batch_size: int) -> th.Tensor | None:
        """Per-sample z ``[len(group) * batch_size, m]`` for a batch that stacks the group's tasks in order."""
        if not self.use_task_rep:
            return None
        zs = np.stack([self.task_z(runner.info.task_id) for runner in group]).astype(np.float32)
        return th.as_tensor(np.repeat(zs, batch_size, axis=0), device=self.device)

    def _td_loss(
        self, batch: EpisodeBatch, layout: EntityLayout, z: th.Tensor | None, n_tasks: int = 1
    ) -> tuple[th.Tensor, th.Tensor]:
        """The TD loss of a batch and its mean chosen Q_tot (:func:`~sb3_mattar.mattar.losses.team_td_loss`)."""
        return team_td_loss(self.policy, batch, layout, z, self.gamma, self.td_lambda, n_tasks, self.device)

    def dump_logs(self) -> None:
        """Write the rollout statistics (overall and per task) and the time figures."""
        runners = self._runners

        def record_mean(key: str, values: list[float]) -> None:
            if values:
                self.logger.record(key, safe_mean(values))

        elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        record_mean("rollout/ep_rew_mean", [r for runner in runners.values() for r in runner.ep_rewards])
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_len_mean", safe_mean([ep["l"] for ep in self.ep_info_buffer]))
        record_mean("rollout/success_rate", [s for runner in runners.values() for s in runner.ep_successes])
        if len(runners) > 1:
            for task_id, runner in runners.items():
                short = task_id.split("/")[-1]
                record_mean(f"rollout/ep_rew_mean_{short}", list(runner.ep_rewards))
                record_mean(f"rollout/success_rate_{short}", list(runner.ep_successes))
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        self.logger.record("train/epsilon", self.exploration_rate)
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """Train on ``env`` (one task or a list) from now on; registered task ids keep their z.

        :param env: the task(s).
        :param force_reset: kept for SB3's signature: new training tasks always start new episodes.
        """
        self._set_training_tasks(env)
        if self.seed is not None:
            self._seed_task_envs(self.seed)


def _task_seed(seed: int, k: int) -> int:
    return seed + 1000 * k
