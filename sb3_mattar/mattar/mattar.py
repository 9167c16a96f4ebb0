"""MATTAR: multi-agent multi-task value decomposition with task representations (DESIGN.md section 3)."""

from __future__ import annotations

import dataclasses
import io
import pathlib
import sys
import time
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import save_to_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout, LayoutError
from sb3_mattar.common.team_env import TaskContractError
from sb3_mattar.common.utils import (
    check_n_threads,
    make_task_vec_env,
    task_episode_limit,
    task_id_of,
    task_layout,
    with_torch_threads,
)
from sb3_mattar.common.validation import (
    NonFiniteError,
    check_bool,
    check_choice,
    check_finite_array,
    check_finite_loss,
    check_int,
    check_mask,
    check_number,
    check_optional_dict,
    check_schedule_or_number,
    mask_values_ok,
)
from sb3_mattar.common.vec_env import TeamVecEnv
from sb3_mattar.mattar.buffers import EpisodeBatch, EpisodeBuffer, concat_batches
from sb3_mattar.mattar.checkpoint import load_buffers, load_checkpoint, save_buffers, save_checkpoint
from sb3_mattar.mattar.losses import masked_td_loss, td_targets
from sb3_mattar.mattar.policies import _MASKED, PINPolicy
from sb3_mattar.mattar.representation import RepresentationMixin
from sb3_mattar.mattar.saving import PLAIN_KEY, encode_save_data, safe_load_arguments
from sb3_mattar.mattar.task_rep import orthonormal_representations

SelfMATTAR = TypeVar("SelfMATTAR", bound="MATTAR")

TASK_REPS = ("learned", "zero")
UPDATE_SCHEDULES = ("per_task", "summed")
EXPLORATION_SCHEDULES = ("per_task", "global")


@dataclasses.dataclass
class TaskInfo:
    """What the model knows about one task (saved with the model).

    :param task_id: the task's id.
    :param layout: its entity layout.
    :param z: its representation ``[task_rep_dim]`` (fixed for sources, inferred by ``adapt`` otherwise).
    :param is_source: whether it is a source task (policy trained on it with a fixed z).
    :param episode_limit: its episode length limit, when known.
    """

    task_id: str
    layout: EntityLayout
    z: np.ndarray
    is_source: bool
    episode_limit: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (what a saved model holds)."""
        return {
            "task_id": self.task_id,
            "layout": self.layout.to_dict(),
            "z": np.asarray(self.z, dtype=np.float32).tolist(),
            "is_source": bool(self.is_source),
            "episode_limit": None if self.episode_limit is None else int(self.episode_limit),
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "task") -> TaskInfo:
        """The inverse of :meth:`to_dict`, checked: a ValueError names ``where`` and the field."""
        if not isinstance(data, dict) or not {"task_id", "layout", "z", "is_source"} <= set(data):
            raise ValueError(f"{where} must be an object with task_id, layout, z and is_source, got {data!r:.200}")
        try:
            layout = EntityLayout.from_dict(data["layout"])
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}.layout is not a valid entity layout: {e}") from e
        z = data["z"]
        if not isinstance(z, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in z):
            raise ValueError(f"{where}.z must be a list of numbers")
        z = np.asarray(z, dtype=np.float32)
        if not np.isfinite(z).all():
            raise ValueError(f"{where}.z holds NaN or infinite values")
        limit = data.get("episode_limit")
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
            raise ValueError(f"{where}.episode_limit must be an int >= 1 or null, got {limit!r}")
        if not isinstance(data["is_source"], bool) or not isinstance(data["task_id"], str):
            raise ValueError(f"{where}: task_id must be a string and is_source a bool")
        return cls(data["task_id"], layout, z, data["is_source"], limit)


class TaskRunner:
    """Everything needed to collect episodes of one training task (not saved): VecEnv, buffer, GRU state."""

    def __init__(self, info: TaskInfo, vec_env: VecEnv, buffer: EpisodeBuffer, stats_window_size: int) -> None:
        self.info, self.vec_env, self.buffer = info, vec_env, buffer
        self.last_obs: dict[str, np.ndarray] | None = None
        self.hidden: th.Tensor | None = None
        self.ep_rewards: deque = deque(maxlen=stats_window_size)
        self.ep_successes: deque = deque(maxlen=stats_window_size)
        self.n_episodes = 0
        self.n_steps = 0  # env steps collected on this task (its own epsilon schedule)
        # our batched cores build masks from tables (TeamEnv checks those of other envs itself); others: every step
        self.check_masks = not isinstance(vec_env, TeamVecEnv)
        # the task as it was given (an id can be built again, e.g. for phase 1's validation data)
        self.source: Any = None


class MATTAR(RepresentationMixin, BaseAlgorithm):
    """Multi-agent policy transfer via task relationship modeling (MATTAR).

    Value decomposition (QMIX with a population-invariant network, :class:`PINPolicy`) trained on
    several source tasks at once, each conditioned on its fixed task representation z (random
    orthonormal vectors, Gram-Schmidt). Each source task has its own VecEnv (``n_envs`` copies),
    episode buffer and z. Tasks are visited round-robin: one rollout collects ``n_envs`` episodes
    of a task, then ``gradient_steps`` updates per collected episode follow. With
    ``update_schedule="per_task"`` (the authors' multi-task loop) each of them is a double-Q TD
    update on ``batch_size`` episodes of the task just collected; with ``"summed"`` every update
    samples ``batch_size`` episodes from each source buffer and sums the per-task losses (each
    update then costs about one single-task update per source).

    Defaults follow the paper / pymarl's QMIX (DESIGN.md section 3): gamma 0.99, batch 32
    episodes, buffer 5000 episodes, lr 5e-4 with Adam as EPyMARL's QMIX (pymarl's RMSprop with
    alpha 0.99, eps 1e-5: ``policy_kwargs=dict(optimizer_class=th.optim.RMSprop)``), grad-norm clip
    10, target update every 200 episodes (counted over all tasks), epsilon 1.0 -> 0.05 over 50k
    steps, 8 parallel envs per task.

    Time limits are not terminal states: a truncated episode bootstraps from its last observation,
    a terminated one does not.

    Speed: the networks run whole episode batches at once (see :class:`PINPolicy`). The library
    works with ``n_threads`` torch threads (default 1, much faster than torch's default on a small or
    shared CPU; ``benchmarks/threads.py``) and gives the caller's setting back afterwards.

    Phase 1 has its own budget (``repr_steps`` random-policy steps per source, at most
    ``repr_updates`` explainer updates): ``total_timesteps`` of ``learn()`` counts phase 2 only.

    :param policy: ``"PINPolicy"`` or a policy class.
    :param env: the source task(s): one env id / TeamEnv / PettingZoo ParallelEnv / VecEnv, or a list.
    :param learning_rate: learning rate (constant or schedule of the remaining progress).
    :param buffer_size: episodes kept per task.
    :param batch_size: episodes sampled per task per update.
    :param gamma: discount factor.
    :param target_update_interval: episodes (over all tasks) between hard target network updates.
    :param exploration_initial_eps: initial epsilon of epsilon-greedy.
    :param exploration_final_eps: final epsilon.
    :param exploration_steps: env steps of the linear epsilon decay: each task's own steps with
        ``exploration_schedule="per_task"``, the steps of all tasks together with ``"global"``.
    :param max_grad_norm: gradient norm clip.
    :param gradient_steps: gradient steps per collected episode (may be fractional, e.g. 0.25).
    :param update_schedule: ``"per_task"`` (each update on the batch of the task just collected) or
        ``"summed"`` (each update sums a batch of every source task).
    :param exploration_schedule: ``"per_task"`` (epsilon anneals over each task's own steps) or ``"global"``.
    :param td_lambda: lambda of the TD(lambda) targets (0: 1-step double-Q targets as in pymarl's QMIX).
        The default 0.8 spreads a sparse success reward back along the episode in one update: on a
        2-agent rendezvous task with a success-only reward (tests/test_learning.py) 1-step targets reach
        0.03 greedy success after 40k steps, lambda 0.6 reaches 0.47, lambda 0.8 1.00 (seeds 0 and 1).
    :param n_envs: parallel copies of each task.
    :param task_rep: ``"learned"`` (z of each task) or ``"zero"`` (z = 0 on non-source tasks: the
        paper's "0 task rep." ablation).
    :param use_task_rep: False removes z from the networks and skips phase 1 (the paper's
        "w/o task rep." ablation).
    :param task_rep_dim: dimension m of z (>= number of source tasks).
    :param repr_steps: random-policy samples per source task for phase 1 (representation learning).
    :param lambda1: weight of the observation prediction loss of the explainer.
    :param lambda2: weight of the reward prediction loss of the explainer.
    :param lambda_h: weight of the entropy term when inferring an unseen task's z; the objective is
        ``loss + lambda_h * H(mu)``, so a positive value *minimises* the entropy (a sparse mu).
    :param lambda_loc: weight of the locality term ``sum_i mu_i J(z_i)`` at transfer (0: the paper's objective).
    :param repr_updates: explainer training steps in phase 1 (each sums the loss over all sources), at
        most: with ``repr_patience`` phase 1 stops once the validation loss has converged.
    :param repr_patience: phase 1 measures the explainer's loss on held-out random-policy steps
        every 100 updates (``repr/val_loss``) and, with an int, stops after ``repr_patience``
        measurements in a row without a 1% improvement on the best. None (default) always runs
        ``repr_updates`` updates: on Spread 2/4/7/9 the held-out loss was flat after 100-400 updates
        while mu on the unseen sizes still changed (``benchmarks/phase1_checkpoints.py``), and
        stopping at 400 put Spread-5's mu on Spread-9 (``benchmarks/phase1_speed.py --patience 3``).
    :param repr_batch_size: transitions per source task per explainer training step.
    :param repr_learning_rate: Adam learning rate of the explainer.
    :param adapt_updates: optimisation steps on mu when inferring a task's representation.
    :param adapt_learning_rate: Adam learning rate of mu's logits.
    :param explainer_kwargs: constructor arguments of the
        :class:`~sb3_mattar.mattar.explainer.RepresentationExplainer` (sizes, hypernetwork).
    :param sources: more source tasks, trained on besides ``env`` (rl-zoo passes ``env`` itself and
        the YAML lists the other sources here).
    :param obs_dtype: storage dtype of observations and states in the buffers (``"float32"`` or ``"float16"``).
    :param vec_env_cls: VecEnv class for the task copies (default: the family's fast TeamVecEnv / DummyVecEnv).
    :param env_kwargs: keyword arguments to build envs given by id.
    :param policy_kwargs: extra arguments of the policy (network sizes, optimizer).
    :param stats_window_size: episodes averaged in the rollout statistics.
    :param tensorboard_log: TensorBoard log folder (None: no logging).
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: seed of torch, numpy, exploration, buffer sampling and the envs.
    :param device: torch device (``"auto"``).
    :param n_threads: torch threads while the library works (``learn``, ``adapt``,
        ``infer_task_representation``, ``evaluate``); the caller's setting is restored afterwards.
        Default 1: the networks are small, and on a small or shared CPU one thread is faster than
        torch's one per core, many times so when another job shares the cores
        (``benchmarks/threads.py``). None leaves torch's setting alone.
    :param _init_setup_model: whether to build the networks at creation.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"PINPolicy": PINPolicy}
    policy: PINPolicy

    def __init__(
        self,
        policy: str | type[PINPolicy],
        env: GymEnv | str | Sequence[GymEnv | str] | None,
        learning_rate: float | Schedule = 5e-4,
        buffer_size: int = 5000,
        batch_size: int = 32,
        gamma: float = 0.99,
        target_update_interval: int = 200,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        exploration_steps: int = 50_000,
        max_grad_norm: float = 10.0,
        gradient_steps: float = 1.0,
        update_schedule: str = "per_task",
        exploration_schedule: str = "per_task",
        td_lambda: float = 0.8,
        n_envs: int = 8,
        task_rep: str = "learned",
        use_task_rep: bool = True,
        task_rep_dim: int = 32,
        repr_steps: int = 50_000,
        lambda1: float = 1.0,
        lambda2: float = 10.0,
        lambda_h: float = 0.1,
        lambda_loc: float = 1.0,
        repr_updates: int = 2000,
        repr_patience: int | None = None,
        repr_batch_size: int = 256,
        repr_learning_rate: float = 1e-3,
        adapt_updates: int = 300,
        adapt_learning_rate: float = 0.05,
        explainer_kwargs: dict[str, Any] | None = None,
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
            env=None,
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
        self.buffer_size = buffer_size
        self.batch_size = batch_size
        self.gamma = gamma
        self.target_update_interval = target_update_interval
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_steps = exploration_steps
        self.exploration_rate = exploration_initial_eps
        self.max_grad_norm = max_grad_norm
        self.gradient_steps = gradient_steps
        self.update_schedule = update_schedule
        self.exploration_schedule = exploration_schedule
        self.td_lambda = float(td_lambda)
        self.n_envs = n_envs
        self.task_rep = task_rep
        self.use_task_rep = use_task_rep
        self.task_rep_dim = task_rep_dim
        self.repr_steps = repr_steps
        self.lambda1 = lambda1
        self.lambda2 = lambda2
        self.lambda_h = lambda_h
        self.lambda_loc = lambda_loc
        self.repr_updates = repr_updates
        self.repr_patience = repr_patience
        self.repr_batch_size = repr_batch_size
        self.repr_learning_rate = repr_learning_rate
        self.adapt_updates = adapt_updates
        self.adapt_learning_rate = adapt_learning_rate
        self.explainer_kwargs = dict(explainer_kwargs or {})
        self.explainer = None
        # task id -> TaskRepresentation.to_dict() of every task adapt() registered (saved)
        self.task_representations: dict[str, dict[str, Any]] = {}
        self.repr_loss: dict[str, float] = {}
        # phase 1's record: updates done, whether it stopped early, validation losses (saved)
        self.repr_history: dict[str, Any] = {}
        self._source_data: dict[str, Any] = {}
        self.obs_dtype = obs_dtype
        self.vec_env_cls = vec_env_cls
        self.env_kwargs = env_kwargs
        # the task registry: task id -> TaskInfo (saved); sources keep their z for good
        self.task_registry: dict[str, TaskInfo] = {}
        # one seed for the source z basis, drawn once even without a seed, so later sources stay orthogonal
        self.z_seed = seed if seed is not None else int(np.random.SeedSequence().entropy % (2**32))
        self.model_layout: EntityLayout | None = None
        self.representation_ready = False
        self.current_task: str | None = None
        self._episodes_since_target_update = 0
        self._gradient_step_debt = 0.0
        self._rollout_index = 0
        self._runners: dict[str, TaskRunner] = {}
        # what save_checkpoint(extra=...) stored, after load_checkpoint
        self.checkpoint_extra: dict[str, Any] | None = None
        self._validate_hyperparameters()

        if env is not None:
            extra = list(sources or [])
            self._set_training_tasks([*(env if isinstance(env, (list, tuple)) else [env]), *extra])
        elif _init_setup_model:
            raise ValueError("MATTAR needs at least one source task (env=...)")
        if _init_setup_model:
            self._setup_model()

    # -- hyperparameter validation -------------------------------------------------------------
    def _validate_hyperparameters(self) -> None:
        """Check every public hyperparameter; a ValueError names it, the allowed range and the value.

        Runs in ``__init__`` and again when a model is built or loaded (``_setup_model``), so a
        saved file with an edited value is refused too. A new constructor knob gets its line here.
        """
        check_schedule_or_number(self.learning_rate, "learning_rate")
        check_int(self.buffer_size, "buffer_size", low=1, what="episodes kept per task")
        check_int(self.batch_size, "batch_size", low=1, what="episodes sampled per task per update")
        if self.buffer_size < self.batch_size:
            raise ValueError(
                f"buffer_size={self.buffer_size} is smaller than batch_size={self.batch_size}: a buffer could never hold "
                "a batch, so no update would ever happen; use buffer_size >= batch_size"
            )
        check_number(self.gamma, "gamma", 0.0, 1.0, what="the discount factor")
        check_int(self.target_update_interval, "target_update_interval", low=1, what="episodes between target updates")
        check_number(self.exploration_initial_eps, "exploration_initial_eps", 0.0, 1.0)
        check_number(self.exploration_final_eps, "exploration_final_eps", 0.0, 1.0)
        check_int(self.exploration_steps, "exploration_steps", low=0, what="env steps of the epsilon decay")
        check_number(self.max_grad_norm, "max_grad_norm", low=0.0, low_open=True, allow_inf=True, what="inf: no clipping")
        check_number(
            self.gradient_steps, "gradient_steps", low=0.0, low_open=True, what="updates per collected episode, e.g. 0.5 or 2"
        )
        check_int(self.n_envs, "n_envs", low=1, what="parallel copies of each task")
        check_choice(self.update_schedule, "update_schedule", UPDATE_SCHEDULES)
        check_choice(self.exploration_schedule, "exploration_schedule", EXPLORATION_SCHEDULES)
        check_number(self.td_lambda, "td_lambda", 0.0, 1.0, what="0: one-step targets, 1: Monte Carlo returns")
        check_choice(self.task_rep, "task_rep", TASK_REPS)
        check_bool(self.use_task_rep, "use_task_rep")
        check_int(self.task_rep_dim, "task_rep_dim", low=1, what="dimension of z, >= the number of source tasks")
        check_int(self.repr_steps, "repr_steps", low=1, what="random-policy steps per source task in phase 1")
        check_number(self.lambda1, "lambda1", low=0.0, what="weight of the observation error")
        check_number(self.lambda2, "lambda2", low=0.0, what="weight of the reward error")
        check_number(self.lambda_h, "lambda_h", what="weight of the entropy of mu; negative spreads mu")
        check_number(self.lambda_loc, "lambda_loc", low=0.0, what="weight of the locality term")
        check_int(self.repr_updates, "repr_updates", low=1, what="explainer training steps in phase 1")
        if self.repr_patience is not None:
            check_int(self.repr_patience, "repr_patience", low=1, what="or None: held-out losses without a 1% gain")
        check_int(self.repr_batch_size, "repr_batch_size", low=1, what="transitions per source task per step")
        check_number(self.repr_learning_rate, "repr_learning_rate", low=0.0, low_open=True)
        check_int(self.adapt_updates, "adapt_updates", low=1, what="optimisation steps on mu")
        check_number(self.adapt_learning_rate, "adapt_learning_rate", low=0.0, low_open=True)
        check_optional_dict(self.explainer_kwargs, "explainer_kwargs")
        check_choice(self.obs_dtype, "obs_dtype", ("float32", "float16"))
        if self.vec_env_cls is not None and not (isinstance(self.vec_env_cls, type) and issubclass(self.vec_env_cls, VecEnv)):
            raise ValueError(f"vec_env_cls must be a VecEnv class (e.g. SubprocVecEnv) or None, got {self.vec_env_cls!r}")
        check_optional_dict(self.env_kwargs, "env_kwargs")
        check_optional_dict(self.policy_kwargs, "policy_kwargs")
        check_int(self._stats_window_size, "stats_window_size", low=1, what="episodes averaged in the statistics")
        check_int(self.verbose, "verbose", low=0, high=2)
        check_n_threads(getattr(self, "n_threads", None))
        if self.seed is not None:
            check_int(self.seed, "seed", low=0)

    # -- setup ---------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        self._validate_hyperparameters()
        if self.model_layout is None:
            raise ValueError("MATTAR has no task: give it source tasks (env=...) before building the networks")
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
        self._setup_explainer()

    def set_random_seed(self, seed: int | None = None) -> None:
        if seed is None:
            return
        super().set_random_seed(seed)
        self._rng = np.random.default_rng(seed)
        for k, runner in enumerate(self._runners.values()):
            runner.vec_env.seed(seed + 1000 * k)

    def _make_vec_env(self, env: Any, n_envs: int | None = None, seed: int | None = None) -> VecEnv:
        return make_task_vec_env(
            env,
            n_envs=n_envs or self.n_envs,
            seed=seed,
            vec_env_cls=self.vec_env_cls,
            env_kwargs=self.env_kwargs,
            verbose=self.verbose,
        )

    def _set_training_tasks(self, env: Any) -> None:
        """Make ``env`` (one task or a list) the tasks trained on: register them, build VecEnvs and buffers.

        A task id already registered keeps its z (a source, or a task adapted earlier: fine-tuning
        with z fixed). A new id becomes a source with the next orthonormal z.
        """
        envs = list(env) if isinstance(env, (list, tuple)) else [env]
        if not envs:
            raise ValueError("need at least one source task, got an empty list")
        if len(envs) > self.task_rep_dim:
            raise ValueError(
                f"{len(envs)} source tasks but task_rep_dim={self.task_rep_dim}: orthogonal task representations "
                "need task_rep_dim >= number of sources"
            )
        runners: dict[str, TaskRunner] = {}
        for k, task in enumerate(envs):
            seed = None if self.seed is None else self.seed + 1000 * k
            vec_env = self._make_vec_env(task, seed=seed)
            task_id = task_id_of(task, vec_env, default=f"task-{len(self.task_registry) + k}")
            if task_id in runners:
                raise ValueError(f"task {task_id!r} appears twice among the training tasks")
            layout = task_layout(vec_env)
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
        first = next(iter(runners.values()))
        self.env = first.vec_env
        self.n_envs = first.vec_env.num_envs
        if getattr(self, "observation_space", None) is None:
            self.observation_space = first.vec_env.observation_space
            self.action_space = first.vec_env.action_space
        if self.current_task is None:
            self.current_task = first.info.task_id
        self._last_obs = None

    def _check_layout(self, layout: EntityLayout, task_id: str) -> None:
        if self.model_layout is None:
            self.model_layout = layout
            return
        layout.check_compatible(self.model_layout, name=f"task {task_id!r}", other_name="the model")
        if self.model_layout.agent_state_group is None and (
            layout.n_agents != self.model_layout.n_agents or layout.state_dim != self.model_layout.state_dim
        ):
            raise LayoutError(
                f"task {task_id!r} has a flat layout with {layout.n_agents} agents and state width {layout.state_dim}, "
                f"the model has {self.model_layout.n_agents} and {self.model_layout.state_dim}: without an entity "
                "layout the mixer cannot change team size"
            )

    def _new_source(self, task_id: str, layout: EntityLayout) -> TaskInfo:
        """A new source task with the next row of one fixed Gram-Schmidt basis, so all sources stay orthonormal."""
        index = sum(info.is_source for info in self.task_registry.values())
        if index >= self.task_rep_dim:
            raise ValueError(
                f"{index + 1} source tasks but task_rep_dim={self.task_rep_dim}: orthogonal task representations "
                "need task_rep_dim >= number of sources"
            )
        z = orthonormal_representations(self.task_rep_dim, self.task_rep_dim, seed=self.z_seed)[index]
        return TaskInfo(task_id=task_id, layout=layout, z=z, is_source=True)

    # -- task registry -------------------------------------------------------------------------
    @property
    def task_ids(self) -> list[str]:
        return list(self.task_registry)

    @property
    def source_task_ids(self) -> list[str]:
        return [k for k, info in self.task_registry.items() if info.is_source]

    @property
    def training_task_ids(self) -> list[str]:
        """The tasks ``learn()`` collects from (those with a VecEnv and buffer now)."""
        return list(self._runners)

    def get_task(self, task_id: str) -> TaskInfo:
        """The registry entry of ``task_id`` (KeyError naming the known tasks if unknown)."""
        if task_id not in self.task_registry:
            raise KeyError(f"unknown task {task_id!r}; known tasks: {self.task_ids} (register it, e.g. with adapt())")
        return self.task_registry[task_id]

    def get_task_env(self, task_id: str) -> VecEnv:
        return self._runner(task_id).vec_env

    def get_task_buffer(self, task_id: str) -> EpisodeBuffer:
        return self._runner(task_id).buffer

    def _runner(self, task_id: str) -> TaskRunner:
        if task_id not in self._runners:
            raise KeyError(f"task {task_id!r} has no VecEnv/buffer in this model; training tasks: {self.training_task_ids}")
        return self._runners[task_id]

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

    # -- learning ------------------------------------------------------------------------------
    def _epsilon(self, runner: TaskRunner) -> float:
        """Epsilon of the linear decay, after this task's own steps (``"per_task"``) or all steps."""
        steps = runner.n_steps if self.exploration_schedule == "per_task" else self.num_timesteps
        frac = min(1.0, steps / max(1, self.exploration_steps))
        return self.exploration_initial_eps + frac * (self.exploration_final_eps - self.exploration_initial_eps)

    @with_torch_threads
    def learn(
        self: SelfMATTAR,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MATTAR",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        env: Any = None,
    ) -> SelfMATTAR:
        """Train the policy on the source tasks for ``total_timesteps`` env steps (over all tasks).

        Runs phase 1 first, once, when ``use_task_rep`` (``_setup_representation``; its budget is its
        own: ``repr_steps`` and ``repr_updates``, not ``total_timesteps``). On a KeyboardInterrupt the
        running episodes are dropped, the model is left consistent (it can be saved and trained
        further) and the interrupt is re-raised.

        :param total_timesteps: env steps to collect in phase 2 (each vectorised step counts ``n_envs``).
        :param callback: SB3 callback(s), called after every vectorised env step.
        :param log_interval: log every ``log_interval`` rollouts (one rollout = ``n_envs`` episodes of one task).
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: reset the step counter (and the envs).
        :param progress_bar: show SB3's progress bar (and phase 1's bars).
        :param env: train on these tasks from now on (see :meth:`set_env`; e.g. fine-tuning an adapted
            task with its z fixed).
        """
        check_int(total_timesteps, "total_timesteps", low=0, what="env steps to collect")
        if env is not None:
            self.set_env(env)
        if not self._runners:
            raise ValueError("no training task: pass env= to MATTAR.load(), or call set_env(), before learn()")
        last_obs = self._last_obs
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._reset_runners(force=reset_num_timesteps, first_obs=None if self._last_obs is last_obs else self._last_obs)
        callback.on_training_start(locals(), globals())
        runners = list(self._runners.values())
        try:
            while self.num_timesteps < total_timesteps:
                runner = runners[self._rollout_index % len(runners)]
                n_episodes = self._collect_rollout(runner, callback)
                if n_episodes is None:
                    break
                # counted once complete: at a rollout start every counter describes finished work (checkpoints)
                self._rollout_index += 1
                # the learning-rate schedule reads the remaining progress (SB3's convention: 1 -> 0); a rollout
                # ends past total_timesteps (it finishes its episodes), so clamp: a negative rate would ascend
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                self._current_progress_remaining = max(0.0, self._current_progress_remaining)
                self._after_episodes(n_episodes, runner)
                if log_interval and self._rollout_index % log_interval == 0:
                    self.dump_logs()
        except (KeyboardInterrupt, NonFiniteError, TaskContractError):
            # an interrupted step may have left an env half-stepped, a bad one was not stored: restart all running episodes
            for runner in runners:
                runner.last_obs = None
            self._last_obs = None
            callback.on_training_end()
            raise
        callback.on_training_end()
        return self

    def _reset_runners(self, force: bool, first_obs: dict[str, np.ndarray] | None = None) -> None:
        for k, runner in enumerate(self._runners.values()):
            if not force and runner.last_obs is not None:
                continue
            obs = first_obs if (k == 0 and first_obs is not None) else runner.vec_env.reset()
            runner.last_obs = obs
            n_agents = runner.info.layout.n_agents
            runner.hidden = self.policy.agent_net.initial_state(runner.vec_env.num_envs * n_agents)
            runner.buffer.start(obs["obs"], obs["state"], obs["action_mask"])
        self._last_obs = next(iter(self._runners.values())).last_obs

    def _collect_rollout(self, runner: TaskRunner, callback: BaseCallback) -> int | None:
        """Step one task's VecEnv until ``n_envs`` episodes end; None when a callback stops training."""
        vec_env, buffer, layout = runner.vec_env, runner.buffer, runner.info.layout
        n_envs, n_agents = vec_env.num_envs, layout.n_agents
        z = self._z_tensor(self.task_z(runner.info.task_id), n_envs)
        self.policy.set_training_mode(False)
        callback.on_rollout_start()
        finished = 0
        while finished < n_envs:
            obs = runner.last_obs
            self.exploration_rate = self._epsilon(runner)
            actions, runner.hidden = self.policy.act(
                th.as_tensor(obs["obs"], dtype=th.float32, device=self.device),
                th.as_tensor(obs["action_mask"], device=self.device).bool(),
                layout,
                z,
                runner.hidden,
                self.exploration_rate,
                self._rng,
            )
            new_obs, rewards, dones, infos = vec_env.step(actions)
            if runner.check_masks and not mask_values_ok(new_obs["action_mask"]):
                check_mask(new_obs["action_mask"], f"task {runner.info.task_id!r}: action_mask", exc=TaskContractError)
            self.num_timesteps += n_envs
            runner.n_steps += n_envs
            done_idx = np.flatnonzero(dones)
            next_obs = _with_terminal_obs(new_obs, infos, done_idx)
            truncated = np.array([infos[i].get("TimeLimit.truncated", False) for i in done_idx], dtype=bool)
            terminated = np.zeros(n_envs, dtype=bool)
            terminated[done_idx] = ~truncated
            buffer.add_step(actions, rewards, terminated, next_obs["obs"], next_obs["state"], next_obs["action_mask"])
            if done_idx.size:
                buffer.finish(done_idx)
                buffer.start(new_obs["obs"], new_obs["state"], new_obs["action_mask"], done_idx)
                hidden = runner.hidden.view(1, n_envs, n_agents, -1)
                hidden[:, done_idx] = 0.0
                finished += done_idx.size
                self._record_episodes(runner, infos, done_idx)
            self._update_info_buffer(infos, dones)
            runner.last_obs = new_obs
            self._last_obs = new_obs
            callback.update_locals(locals())
            if not callback.on_step():
                callback.on_rollout_end()
                return None
        callback.on_rollout_end()
        return finished

    def _record_episodes(self, runner: TaskRunner, infos: list[dict[str, Any]], done_idx: np.ndarray) -> None:
        for i in done_idx:
            info = infos[i]
            runner.n_episodes += 1
            self._episode_num += 1
            if "episode" in info:
                runner.ep_rewards.append(info["episode"]["r"])
            if "is_success" in info:
                runner.ep_successes.append(float(info["is_success"]))

    def _after_episodes(self, n_episodes: int, runner: TaskRunner) -> None:
        """Gradient steps owed for ``n_episodes`` new episodes of ``runner``'s task, then the target update schedule."""
        # which buffers feed the updates: the task just collected, or every source
        task_ids = [runner.info.task_id] if self.update_schedule == "per_task" else None
        learners = [runner] if task_ids else list(self._runners.values())
        # training starts once a buffer holds a batch; episodes before that owe no updates
        if any(r.buffer.can_sample(self.batch_size) for r in learners):
            self._gradient_step_debt += n_episodes * self.gradient_steps
            n_steps = int(self._gradient_step_debt)
            if n_steps > 0:
                self._gradient_step_debt -= n_steps
                self.train(n_steps, task_ids=task_ids)
        self._episodes_since_target_update += n_episodes
        if self._episodes_since_target_update >= self.target_update_interval:
            self._episodes_since_target_update %= self.target_update_interval
            self.policy.update_target()

    def train(self, gradient_steps: int, batch_size: int | None = None, task_ids: Sequence[str] | None = None) -> None:
        """``gradient_steps`` updates; each sums the TD losses of a batch from each of the tasks' buffers.

        Tasks that share an entity layout (e.g. the eight Navigation goals) go through the networks
        as one batch, each sample with its own task's z: the same loss, far fewer small ops.

        :param gradient_steps: number of updates.
        :param batch_size: episodes per task per update (default ``batch_size``).
        :param task_ids: the tasks whose buffers feed every update (default: every training task).
        """
        check_int(gradient_steps, "gradient_steps", low=0, what="updates to run")
        batch_size = self.batch_size if batch_size is None else check_int(batch_size, "batch_size", low=1)
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        chosen = self._runners.values() if task_ids is None else [self._runner(k) for k in task_ids]
        runners = [r for r in chosen if r.buffer.can_sample(batch_size)]
        groups = _group_by_layout(runners)
        z_groups = [self._group_z(group, batch_size) for group in groups]
        params = self.policy.online_parameters()
        losses, q_taken = [], []
        for _ in range(gradient_steps):
            loss = th.zeros((), device=self.device)
            group_losses = []
            for group, z in zip(groups, z_groups, strict=True):
                batch = concat_batches([runner.buffer.sample(batch_size, self._rng) for runner in group])
                group_loss, q_mean = self._td_loss(batch, group[0].info.layout, z, n_tasks=len(group))
                loss = loss + group_loss
                group_losses.append(group_loss)
                q_taken.append(q_mean)
            self.policy.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            # before the step: a non-finite loss or gradient never reaches the parameters
            self._check_update(loss, grad_norm, group_losses, groups)
            self.policy.optimizer.step()
            losses.append(loss.detach())
        self._n_updates += gradient_steps
        # one sync per train() call, not per update
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", th.stack(losses).mean().item())
        self.logger.record("train/q_taken_mean", th.stack(q_taken).mean().item())

    def _check_update(
        self, loss: th.Tensor, grad_norm: th.Tensor, group_losses: list[th.Tensor], groups: list[list[TaskRunner]]
    ) -> None:
        """Raise if the TD loss or its gradient is NaN / infinite (one scalar sync per update)."""
        if bool(th.isfinite(loss + grad_norm)):
            return
        self.policy.optimizer.zero_grad(set_to_none=True)
        where = f"at update {self._n_updates + 1}"
        if not th.isfinite(loss):
            pairs = zip(group_losses, groups, strict=True)
            bad = [r.info.task_id for part, group in pairs if not th.isfinite(part) for r in group]
            check_finite_loss(float(loss), "TD loss", f"{where} (tasks {bad})")
        tasks = [r.info.task_id for group in groups for r in group]
        check_finite_loss(float(grad_norm), "gradient norm of the TD loss", f"{where} (tasks {tasks})")

    def _group_z(self, group: list[TaskRunner], batch_size: int) -> th.Tensor | None:
        """Per-sample z ``[len(group) * batch_size, m]`` for a batch that stacks the group's tasks in order."""
        if not self.use_task_rep:
            return None
        zs = np.stack([self.task_z(runner.info.task_id) for runner in group]).astype(np.float32)
        return th.as_tensor(np.repeat(zs, batch_size, axis=0), device=self.device)

    def _td_loss(
        self, batch: EpisodeBatch, layout: EntityLayout, z: th.Tensor | None, n_tasks: int = 1
    ) -> tuple[th.Tensor, th.Tensor]:
        """Masked double-Q TD loss of a batch of episodes (``n_tasks`` tasks of one layout, stacked in
        equal parts), summed over the tasks, each task's loss averaged over its own filled steps; and
        the mean chosen Q_tot."""
        policy = self.policy
        obs, state, avail = (x.to(self.device) for x in (batch.obs, batch.state, batch.avail))
        actions, reward, terminated, filled = (x.to(self.device) for x in batch[3:])
        q, _ = policy.agent_net(obs, layout, z)  # [B, T+1, n, A], online over the whole sequence
        q_taken = q[:, :-1].gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        q_tot = policy.mixer(q_taken, state[:, :-1], layout, z)
        with th.no_grad():
            q_target, _ = policy.agent_net_target(obs, layout, z)
            # double Q: the online network picks the next action among the available ones
            next_actions = q[:, 1:].detach().masked_fill(~avail[:, 1:], _MASKED).argmax(-1, keepdim=True)
            q_next = q_target[:, 1:].gather(-1, next_actions).squeeze(-1)
            target_tot = policy.mixer_target(q_next, state[:, 1:], layout, z)
            targets = td_targets(reward, terminated, filled, target_tot, self.gamma, self.td_lambda)
        loss = masked_td_loss(q_tot, targets, filled, n_tasks)
        return loss, (q_tot.detach() * filled).sum() / filled.sum()

    # -- logging -------------------------------------------------------------------------------
    def dump_logs(self) -> None:
        """Write the rollout statistics (overall and per task) and the time figures."""
        elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / elapsed)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        rewards = [r for runner in self._runners.values() for r in runner.ep_rewards]
        successes = [s for runner in self._runners.values() for s in runner.ep_successes]
        if rewards:
            self.logger.record("rollout/ep_rew_mean", safe_mean(rewards))
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_len_mean", safe_mean([ep["l"] for ep in self.ep_info_buffer]))
        if successes:
            self.logger.record("rollout/success_rate", safe_mean(successes))
        if len(self._runners) > 1:
            for task_id, runner in self._runners.items():
                short = task_id.split("/")[-1]
                if runner.ep_rewards:
                    self.logger.record(f"rollout/ep_rew_mean_{short}", safe_mean(list(runner.ep_rewards)))
                if runner.ep_successes:
                    self.logger.record(f"rollout/success_rate_{short}", safe_mean(list(runner.ep_successes)))
        self.logger.record("train/epsilon", self.exploration_rate)
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # -- acting --------------------------------------------------------------------------------
    def _resolve_task(self, obs: np.ndarray, task_id: str | None) -> TaskInfo:
        """The task an observation comes from: ``task_id``, else the unique task of that shape, else ``current_task``."""
        if task_id is not None:
            return self.get_task(task_id)
        shape = tuple(obs.shape[-2:])
        matching = [i for i in self.task_registry.values() if (i.layout.n_agents, i.layout.obs_dim) == shape]
        if len(matching) == 1:
            return matching[0]
        if self.current_task is not None and self.current_task in {i.task_id for i in matching}:
            return self.task_registry[self.current_task]
        if not matching:
            known = {k: (i.layout.n_agents, i.layout.obs_dim) for k, i in self.task_registry.items()}
            raise ValueError(
                f"observation 'obs' has shape {obs.shape}: expected [..., n_agents, obs_dim] of a known task "
                f"(task id -> (n_agents, obs_dim): {known})"
            )
        raise ValueError(
            f"observation shape {shape} fits several tasks {[i.task_id for i in matching]}: pass task_id= or call set_task()"
        )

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

        Actions respect ``action_mask``. ``state`` is the GRU state ``[N, n_agents, hidden]`` returned
        by the previous call (None at the start); ``episode_start`` resets it per env. The task's z
        comes from the registry (``task_id``, or the task the observation shape identifies, or
        ``set_task``); ``z`` overrides it. ``deterministic=False`` explores with
        ``exploration_final_eps``.

        :return: ``(actions [n_agents] or [N, n_agents], next GRU state [N, n_agents, hidden])``
        """
        if not isinstance(observation, dict) or "obs" not in observation or "action_mask" not in observation:
            raise ValueError(
                f"expected a TeamEnv observation dict with keys 'obs' and 'action_mask', got {type(observation).__name__}"
            )
        obs = np.asarray(observation["obs"], dtype=np.float32)
        if obs.ndim not in (2, 3):
            raise ValueError(f"observation 'obs' must be [n_agents, obs_dim] or [N, n_agents, obs_dim], got shape {obs.shape}")
        info = self._resolve_task(obs, task_id)
        layout = info.layout
        if obs.shape[-2:] != (layout.n_agents, layout.obs_dim):
            raise ValueError(
                f"observation 'obs' has shape {obs.shape} but task {info.task_id!r} expects "
                f"[..., {layout.n_agents}, {layout.obs_dim}]"
            )
        vectorized = obs.ndim == 3
        obs = obs.reshape(-1, layout.n_agents, layout.obs_dim)
        mask = self._checked_inputs(obs, observation["action_mask"], layout, info.task_id)
        n = obs.shape[0]
        hidden = self._hidden_from_state(state, n, layout.n_agents, episode_start)
        z_used = self.task_z(info.task_id) if z is None else self._checked_z(z)
        actions, hidden = self.policy.act(
            th.as_tensor(obs, device=self.device),
            th.as_tensor(mask, device=self.device),
            layout,
            self._z_tensor(z_used, n),
            hidden,
            epsilon=0.0 if deterministic else self.exploration_final_eps,
            rng=self._rng,
        )
        next_state = hidden.view(n, layout.n_agents, -1).cpu().numpy()
        return (actions if vectorized else actions[0]), next_state

    def _checked_inputs(self, obs: np.ndarray, action_mask: Any, layout: EntityLayout, task_id: str | None) -> np.ndarray:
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

    def _checked_z(self, z: Any) -> np.ndarray:
        """A task representation given by the caller: shape ``(task_rep_dim,)``, finite."""
        z = np.asarray(z, dtype=np.float32)
        if z.shape != (self.task_rep_dim,):
            raise ValueError(f"z must have shape ({self.task_rep_dim},) (task_rep_dim), got {z.shape}")
        check_finite_array(z, "z")
        return z

    def _hidden_from_state(
        self, state: np.ndarray | None, n: int, n_agents: int, episode_start: np.ndarray | None
    ) -> th.Tensor:
        hidden_dim = self.policy.agent_net.hidden_dim
        if state is None:
            hidden = np.zeros((n, n_agents, hidden_dim), dtype=np.float32)
        else:
            hidden = np.array(state, dtype=np.float32).reshape(-1, n_agents, hidden_dim)
            if hidden.shape[0] != n:
                raise ValueError(f"state holds {hidden.shape[0]} GRU states but the observation {n} teams")
        if episode_start is not None:
            hidden[np.asarray(episode_start, dtype=bool).reshape(-1)] = 0.0
        return th.as_tensor(hidden, device=self.device).reshape(1, n * n_agents, hidden_dim)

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
        if isinstance(env, (list, tuple)):
            per_task = {}
            for k, task in enumerate(env):
                result = self.evaluate(task, n_episodes, deterministic, None, z, n_envs, None if seed is None else seed + k)
                per_task[result.pop("task_id")] = result
            keys = ("success_rate", "mean_return", "mean_length")
            return {"per_task": per_task, **{k: float(np.mean([r[k] for r in per_task.values()])) for k in keys}}
        owned = not isinstance(env, VecEnv)
        # an env instance gets copies when it can be rebuilt, else it runs alone (_make_vec_env)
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
        layout = task_layout(vec_env)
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
            actions, state = self._predict_layout(obs, state, starts, deterministic, layout, task_id, z)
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

    def _predict_layout(
        self,
        obs: dict[str, np.ndarray],
        state: np.ndarray | None,
        starts: np.ndarray,
        deterministic: bool,
        layout: EntityLayout,
        task_id: str | None,
        z: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        if task_id is not None:
            return self.predict(obs, state, starts, deterministic, task_id=task_id, z=z)
        # an env outside the registry: act with the given z and the env's own layout
        n = obs["obs"].shape[0]
        mask = self._checked_inputs(np.asarray(obs["obs"], dtype=np.float32), obs["action_mask"], layout, None)
        hidden = self._hidden_from_state(state, n, layout.n_agents, starts)
        actions, hidden = self.policy.act(
            th.as_tensor(obs["obs"], dtype=th.float32, device=self.device),
            th.as_tensor(mask, device=self.device),
            layout,
            self._z_tensor(self._checked_z(z), n),
            hidden,
            epsilon=0.0 if deterministic else self.exploration_final_eps,
            rng=self._rng,
        )
        return actions, hidden.view(n, layout.n_agents, -1).cpu().numpy()

    # -- environments, saving --------------------------------------------------------------------
    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """Train on ``env`` (one task or a list) from now on; registered task ids keep their z."""
        self._set_training_tasks(env)
        if self.seed is not None:
            for k, runner in enumerate(self._runners.values()):
                runner.vec_env.seed(self.seed + 1000 * k)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_runners", "_rng", "_source_data", "explainer", "checkpoint_extra"]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the model in SB3's zip format; this package's fields are plain JSON data (no pickle).

        SB3's own non-JSON fields are written SB3's way (so its tools read the file) and as plain
        twins, from which :meth:`load` rebuilds them without unpickling; see
        :mod:`sb3_mattar.mattar.saving`.

        :param path: file or file-like object.
        :param exclude: attributes not to save, besides the default ones.
        :param include: attributes to save even though they are excluded by default.
        """
        excluded = (set(exclude or ()) | set(self._excluded_save_params())) - set(include or ())
        state_dicts, torch_variables = self._get_torch_save_params()
        excluded |= {name.split(".")[0] for name in state_dicts + torch_variables}
        data = encode_save_data(self, {k: v for k, v in self.__dict__.items() if k not in excluded})
        save_to_zip_file(path, data=data, params=self.get_parameters(), pytorch_variables={})

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "policy.optimizer"]
        if self.explainer is not None:
            state_dicts.append("explainer")
        return state_dicts, []

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMATTAR],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        allow_pickle: bool = False,
        **kwargs: Any,
    ) -> SelfMATTAR:
        """Load a model without unpickling anything; ``env`` (one task or a list, any team size of the
        family) makes it trainable again.

        SB3's loader unpickles every field it could not store as JSON (``policy_class``, the spaces,
        ``lr_schedule``, and ``learning_rate`` / ``policy_kwargs`` when they hold functions or
        classes), so a crafted file could run code. Here those fields are rebuilt from the plain
        data this package saves beside them and passed to SB3 as ``custom_objects``; a file with
        any other pickled field is refused (:class:`~sb3_mattar.mattar.saving.UnsafeModelFileError`,
        naming the fields) unless ``custom_objects`` gives their values or ``allow_pickle=True``
        says the file is trusted. Weights are read with ``torch.load(weights_only=True)``. Files
        saved before this format pickled the task registry: they load only with ``allow_pickle=True``
        (save them again to convert them). The loaded hyperparameters are validated.

        :param path: the model file (or a file-like object).
        :param env: the training tasks to train on further (None: prediction, evaluation, adapt).
        :param device: torch device.
        :param custom_objects: values that replace fields of the file (never unpickled).
        :param print_system_info: print the saving and current systems' versions.
        :param force_reset: unused (a loaded model always starts new episodes).
        :param allow_pickle: unpickle the fields that have no plain form; only for files you trust.
        :param kwargs: attributes to set on the loaded model (as SB3's ``load``).
        """
        safe_objects = safe_load_arguments(cls, path, custom_objects, allow_pickle, kwargs)
        model = super().load(
            path, env=None, device=device, custom_objects=safe_objects, print_system_info=print_system_info, **kwargs
        )
        model.__dict__.pop(PLAIN_KEY, None)
        model._runners = {}
        model._source_data = {}
        if env is not None:
            model.set_env(env)
        return model

    # -- buffers and checkpoints ------------------------------------------------------------------
    @property
    def replay_buffer(self) -> dict[str, EpisodeBuffer] | None:
        """Training task id -> its episode buffer (None without training tasks).

        SB3's ``CheckpointCallback(save_replay_buffer=True)`` looks for this attribute, then calls
        :meth:`save_replay_buffer`.
        """
        return {task_id: runner.buffer for task_id, runner in self._runners.items()} or None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save every training task's finished episodes: one zip of JSON metadata and ``.npy`` arrays (no pickle).

        A path is written atomically (a temporary file in the same folder, then ``os.replace``).
        """
        save_buffers(self, path)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Load buffers saved by :meth:`save_replay_buffer` into the training tasks with the same ids.

        Nothing is unpickled. The metadata is checked first (layout, episode limit, position within
        the saved size, the ``full`` flag, array shapes and dtypes, actions in range, finite values);
        a task id the model does not train on is skipped with a warning. With a different
        ``buffer_size`` the most recent episodes that fit are kept.

        :raise CheckpointError: (a ValueError) naming the task and field that does not fit.
        """
        load_buffers(self, path)

    def save_checkpoint(self, path: str | pathlib.Path, extra: dict[str, Any] | None = None) -> pathlib.Path:
        """Save a checkpoint that :meth:`load_checkpoint` resumes exactly: the model (as :meth:`save`), every
        training task's episode buffer and running episodes, the counters, episode statistics and random states.

        The file is written to a temporary name in the same folder and moved into place atomically.
        Called between rollouts (as :class:`~sb3_mattar.mattar.checkpoint.MATTARCheckpointCallback`
        does), resuming repeats the uninterrupted run step for step on our batched task families;
        envs that cannot save their state (DummyVecEnv of PettingZoo envs, SMAX) start new episodes.
        See :mod:`sb3_mattar.mattar.checkpoint` for the contents.

        :param path: the file (``.zip`` added when it has no suffix).
        :param extra: JSON-able data of the caller's, given back as ``model.checkpoint_extra`` on loading.
        :return: the path written.
        """
        return save_checkpoint(self, path, extra)

    @classmethod
    def load_checkpoint(
        cls: type[SelfMATTAR],
        path: str | pathlib.Path,
        env: Any = None,
        device: th.device | str = "auto",
        **kwargs: Any,
    ) -> SelfMATTAR:
        """Load a :meth:`save_checkpoint` file ready to go on training.

        Continue a run of ``total`` steps with
        ``model.learn(total - model.num_timesteps, reset_num_timesteps=False)``.

        :param path: the checkpoint file.
        :param env: the training tasks, in the checkpoint's order or any order (default: rebuilt from
            their ids, which works for ``mattar/`` and other registered gymnasium ids).
        :param device: torch device.
        :param kwargs: passed on to :meth:`load`.
        """
        return load_checkpoint(cls, path, env=env, device=device, **kwargs)


def _with_terminal_obs(
    new_obs: dict[str, np.ndarray], infos: list[dict[str, Any]], done_idx: np.ndarray
) -> dict[str, np.ndarray]:
    """``new_obs`` with the rows of finished envs replaced by their ``terminal_observation``."""
    if done_idx.size == 0:
        return new_obs
    out = {k: v.copy() for k, v in new_obs.items()}
    for i in done_idx:
        terminal = infos[i].get("terminal_observation")
        if terminal is not None:
            for key in out:
                out[key][i] = terminal[key]
    return out


def _group_by_layout(runners: list[TaskRunner]) -> list[list[TaskRunner]]:
    """Runners grouped by entity layout, in order of first appearance."""
    groups: dict[EntityLayout, list[TaskRunner]] = {}
    for runner in runners:
        groups.setdefault(runner.info.layout, []).append(runner)
    return list(groups.values())
