"""MATTAR: multi-agent policy transfer via task relationship modeling (docs/design.md).

The value-decomposition learner (:class:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition`)
plus the task representations: phase 1 trains the representation explainer on the sources
(:mod:`~sb3_mattar.mattar.phase1`), and transfer infers an unseen task's z from the frozen explainer
(:mod:`~sb3_mattar.mattar.transfer`).
"""

from __future__ import annotations

import pathlib
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import configure_logger

from sb3_mattar.common.tasks import get_layout, task_episode_limit, task_id_of
from sb3_mattar.common.utils import with_torch_threads
from sb3_mattar.common.validation import check_int, check_optional_dict
from sb3_mattar.mattar.checkpoint import transition_from_state, transition_state
from sb3_mattar.mattar.explainer import RepresentationExplainer
from sb3_mattar.mattar.hyperparameters import full_group, validate_representation
from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition
from sb3_mattar.mattar.phase1 import SOURCE_ERROR_SAMPLES, Phase1Source, held_out_steps, run_phase1
from sb3_mattar.mattar.policies import PINPolicy
from sb3_mattar.mattar.task_rep import TaskRepresentation
from sb3_mattar.mattar.transfer import fit_task_weights
from sb3_mattar.mattar.transitions import TransitionData, collect_random_transitions


class MATTAR(MultiTaskValueDecomposition):
    """Multi-agent policy transfer via task relationship modeling (MATTAR).

    Value decomposition on several source tasks at once, each conditioned on its fixed task
    representation z (random orthonormal vectors, Gram-Schmidt); the learner and its parameters
    are those of :class:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition`.

    Phase 1 runs once, before the first policy step of ``learn()``: ``phase1_kwargs["steps"]``
    random-policy steps per source train the representation explainer (a hypernetwork from z to a
    forward model). Its budget is its own: ``total_timesteps`` counts phase 2 only. ``adapt(env)``
    then infers an unseen task's z as a convex combination of the sources' with the explainer
    frozen, and registers it for ``predict`` / ``evaluate`` (zero-shot transfer).

    :param policy: ``"PINPolicy"`` or a policy class.
    :param env: the source task(s): one env id / TeamEnv / PettingZoo ParallelEnv / VecEnv, or a list.
    :param phase1_kwargs: phase 1's settings (:class:`~sb3_mattar.mattar.hyperparameters.Phase1Config`):
        ``steps``, ``updates``, ``patience``, ``batch_size``, ``learning_rate``, ``lambda1``, ``lambda2``.
    :param transfer_kwargs: the transfer objective's settings
        (:class:`~sb3_mattar.mattar.hyperparameters.TransferConfig`): ``updates``, ``learning_rate``,
        ``lambda_h``, ``lambda_loc``.
    :param explainer_kwargs: constructor arguments of the
        :class:`~sb3_mattar.mattar.explainer.RepresentationExplainer` (sizes, hypernetwork).
    :param finetune_initial_eps: where the epsilon decay of a task registered by ``adapt()`` starts when
        ``learn(env=...)`` fine-tunes on it (None: ``exploration_final_eps``, as the authors' code, which resumes
        the step counter with the model). Starting at ``exploration_initial_eps`` instead fills the new task's
        buffer with near-random episodes and can lose the transferred policy (docs/results.md, "Figure 4:
        fine-tuning"). Source tasks, and tasks given a z by ``register_task``, start at
        ``exploration_initial_eps``.
    :param kwargs: the learner's parameters (``learning_rate``, ``buffer_size``, ``gradient_steps``,
        ``use_task_rep``, ``task_rep_dim``, ``seed``, ``n_threads``... see
        :class:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition`).
    """

    def __init__(
        self,
        policy: str | type[PINPolicy],
        env: GymEnv | str | Sequence[GymEnv | str] | None,
        learning_rate: float | Schedule = 5e-4,
        phase1_kwargs: dict[str, Any] | None = None,
        transfer_kwargs: dict[str, Any] | None = None,
        explainer_kwargs: dict[str, Any] | None = None,
        finetune_initial_eps: float | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        self.phase1_kwargs = full_group("phase1_kwargs", phase1_kwargs)
        self.transfer_kwargs = full_group("transfer_kwargs", transfer_kwargs)
        self.explainer_kwargs = dict(explainer_kwargs or {})
        self.finetune_initial_eps = finetune_initial_eps
        self.explainer: RepresentationExplainer | None = None
        # task id -> TaskRepresentation.to_dict() of every task adapt() registered (saved)
        self.task_representations: dict[str, dict[str, Any]] = {}
        # phase 1's record: final losses, updates done, whether it stopped early, validation losses (saved)
        self.repr_loss: dict[str, float] = {}
        self.repr_history: dict[str, Any] = {}
        self.representation_ready = False
        self._source_data: dict[str, TransitionData] = {}
        super().__init__(policy, env, learning_rate=learning_rate, _init_setup_model=_init_setup_model, **kwargs)

    def _validate_hyperparameters(self) -> None:
        super()._validate_hyperparameters()
        validate_representation(self)

    def _initial_epsilon(self, task_id: str) -> float:
        """An adapted task fine-tunes a transferred policy: exploring it from epsilon 1 would discard that policy."""
        if task_id not in self.task_representations:
            return self.exploration_initial_eps
        start = self.finetune_initial_eps
        return self.exploration_final_eps if start is None else start

    def _setup_model(self) -> None:
        super()._setup_model()
        self.explainer = None
        if self.use_task_rep:
            kwargs = {"task_rep_dim": self.task_rep_dim, **self.explainer_kwargs}
            self.explainer = RepresentationExplainer(self.model_layout, **kwargs).to(self.device)

    # -- phase 1 --------------------------------------------------------------------------------
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: Any = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        """SB3's set-up of ``learn()``, with phase 1 in front of it the first time (``repr/*`` figures go
        to the logger and TensorBoard run that phase 2 then uses)."""
        if not self.use_task_rep or self.representation_ready:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        self.train_explainer(progress_bar=progress_bar, total_timesteps=total_timesteps)
        self.representation_ready = True  # also when phase 1 found no source to learn from
        custom, self._custom_logger = self._custom_logger, True  # SB3 would open a second run
        try:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        finally:
            self._custom_logger = custom

    @with_torch_threads
    def train_explainer(self, progress_bar: bool = False, total_timesteps: int | None = None) -> None:
        """Phase 1 now: collect random-policy steps on every source task and train the representation explainer
        (the source z's are fixed; the explainer learns what each z means).

        ``learn()`` calls it before its first policy step; call it yourself to time phase 1 apart.
        A held-out set of random-policy steps per source (from a fresh copy of a task given by id)
        gives the validation loss (``repr/val_loss``), which stops training early with ``patience``.

        :param progress_bar: show progress bars (collection, explainer updates).
        :param total_timesteps: phase 2's budget, only to say that phase 1's is separate.
        """
        if not self.use_task_rep:
            raise ValueError("use_task_rep=False (the 'w/o task rep.' ablation): there is no phase 1")
        sources = [self._phase1_source(runner) for runner in self._runners.values() if runner.info.is_source]
        if sources and self.verbose >= 1:
            p = self.phase1_kwargs
            budget = f"{'at most ' if p['patience'] else ''}{p['updates']} explainer updates"
            later = f": total_timesteps={total_timesteps} counts phase 2 only" if total_timesteps is not None else ""
            print(
                f"Phase 1 (task representations): {len(sources)} source tasks x {p['steps']} random-policy steps "
                f"(+{held_out_steps(p['steps'])} held out), then {budget}. This budget is its own (phase1_kwargs){later}"
            )
        if sources:
            logger = getattr(self, "_logger", None)  # None when phase 1 runs outside learn()
            result = run_phase1(self.explainer, sources, self.phase1_kwargs, self.seed, logger, progress_bar, self.verbose)
            self.repr_loss, self.repr_history, self._source_data = result.final_loss, result.record, result.source_samples
            # the random policy stepped the training VecEnvs: the policy starts fresh episodes
            for runner in self._runners.values():
                runner.last_obs = None
            self._last_obs = None
        self.representation_ready = True

    def skip_phase1(self) -> None:
        """Train the policy without phase 1: for z given by hand (``register_task``), e.g. a policy learnt
        from scratch with a z another model inferred. Transfer then has no trained explainer to use."""
        self.representation_ready = True
        self.repr_history = {"skipped": True}

    def _phase1_source(self, runner: Any) -> Phase1Source:
        # a task given by id gets a fresh copy for its held-out steps; an instance gives its own VecEnv
        source = runner.source
        held_out = (lambda seed: self._make_vec_env(source, seed=seed)) if isinstance(source, str) else None
        return Phase1Source(runner.info.task_id, runner.vec_env, runner.info.z, held_out)

    # -- transfer -------------------------------------------------------------------------------
    @with_torch_threads
    def infer_task_representation(
        self,
        env_or_data: Any,
        steps: int = 50_000,
        seed: int | None = None,
        n_updates: int | None = None,
        progress_bar: bool = False,
        transfer_kwargs: dict[str, Any] | None = None,
    ) -> TaskRepresentation:
        """Infer a task's z = sum_i mu_i z_i with the explainer frozen (paper Section 2.1), without
        registering it (see :meth:`adapt`); the objective is ``transfer_kwargs``' (see
        :func:`~sb3_mattar.mattar.transfer.fit_task_weights`).

        To compare objectives on the same samples, collect them once with
        :meth:`collect_transfer_data` and pass the data with a different ``transfer_kwargs``, e.g.
        ``dict(lambda_loc=0.0)`` for the paper's objective.

        :param env_or_data: the task (env id, TeamEnv, PettingZoo env, VecEnv) or its
            :class:`~sb3_mattar.mattar.transitions.TransitionData`.
        :param steps: random-policy env steps to collect when given an env.
        :param seed: seed of collection and inference (default: the model's).
        :param n_updates: optimisation steps on mu (default ``transfer_kwargs["updates"]``).
        :param progress_bar: show progress bars (at ``verbose >= 1`` a line per stage is printed either way).
        :param transfer_kwargs: settings of this call that override the model's ``transfer_kwargs``
            (same keys, :class:`~sb3_mattar.mattar.hyperparameters.TransferConfig`); the model is unchanged.
        :return: the :class:`TaskRepresentation` (``weights``, ``z``, ``loss_curve``, ``source_errors``).
        """
        data = self.collect_transfer_data(env_or_data, steps, seed, progress_bar)
        return self._infer(data, seed, n_updates, progress_bar, transfer_kwargs)

    def collect_transfer_data(
        self, env_or_data: Any, steps: int = 50_000, seed: int | None = None, progress_bar: bool = False
    ) -> TransitionData:
        """The random-policy transitions :meth:`adapt` and :meth:`infer_task_representation` fit mu on.

        :param env_or_data: the task (env id, TeamEnv, PettingZoo env, VecEnv); data is checked and returned.
        :param steps: random-policy env steps to collect (paper: 50k).
        :param seed: seed of the collection (default: the model's).
        :param progress_bar: show a progress bar.
        :return: the :class:`~sb3_mattar.mattar.transitions.TransitionData`, to pass to either method.
        """
        data, vec_env = self._transfer_data(env_or_data, steps, seed, progress_bar)
        if vec_env is not None and vec_env is not env_or_data:
            vec_env.close()
        return data

    @with_torch_threads
    def adapt(
        self,
        env: Any,
        steps: int = 50_000,
        seed: int | None = None,
        n_updates: int | None = None,
        progress_bar: bool = False,
        transfer_kwargs: dict[str, Any] | None = None,
    ) -> TaskRepresentation:
        """Transfer to a (possibly unseen) task: collect, infer its z, register it for ``predict`` / ``evaluate``.

        The task is registered under its id with the inferred z (``task_rep="zero"`` feeds z = 0 to
        the policy instead, the paper's "0 task rep." ablation); the representation is kept in
        ``task_representations`` and saved with the model. A source task keeps its fixed z: its
        inferred representation is returned (useful as a check) but not registered.

        :param env: the task: env id, TeamEnv, PettingZoo env or VecEnv.
        :param steps: random-policy env steps to collect (paper: 50k).
        :param seed: seed of collection and inference (default: the model's).
        :param n_updates: optimisation steps on mu (default ``transfer_kwargs["updates"]``).
        :param progress_bar: show progress bars (at ``verbose >= 1`` a line per stage is printed either way).
        :param transfer_kwargs: settings of this call that override the model's ``transfer_kwargs``.
        :return: the :class:`TaskRepresentation`.
        """
        data, vec_env = self._transfer_data(env, steps, seed, progress_bar)
        rep = self._infer(data, seed, n_updates, progress_bar, transfer_kwargs)
        info = self.task_registry.get(rep.task_id)
        if info is not None and info.is_source:
            warnings.warn(f"{rep.task_id!r} is a source task: its fixed z is kept, the inferred one is only returned")
        else:
            episode_limit = task_episode_limit(vec_env) if vec_env is not None else None
            self.register_task(rep.task_id, rep.z, layout=data.layout, episode_limit=episode_limit)
            self.task_representations[rep.task_id] = rep.to_dict()
        if vec_env is not None and vec_env is not env:
            vec_env.close()
        if self.verbose >= 1:
            print(f"Adapted to {rep.task_id}: " + ", ".join(f"{k} {v:.2f}" for k, v in rep.top(len(rep.weights))))
        return rep

    def get_task_representation(self, task_id: str) -> TaskRepresentation:
        """The representation ``adapt`` inferred for ``task_id``."""
        if task_id not in self.task_representations:
            raise KeyError(f"no adapted task {task_id!r}; adapted tasks: {sorted(self.task_representations)}")
        return TaskRepresentation.from_dict(self.task_representations[task_id])

    def _transfer_data(self, env_or_data: Any, steps: int, seed: int | None, progress_bar: bool) -> tuple[TransitionData, Any]:
        """The new task's random-policy transitions (collected unless given), and the VecEnv they came from."""
        if not self.use_task_rep:
            raise ValueError(
                "this model has use_task_rep=False (the 'w/o task rep.' ablation): there is no task representation "
                "to infer; evaluate the policy on the new task directly"
            )
        if not self.representation_ready:
            raise ValueError("the explainer is not trained yet: call learn() on the source tasks before adapt()")
        if self.repr_history.get("skipped"):
            raise ValueError("this model skipped phase 1 (skip_phase1): its explainer is untrained, so it cannot transfer")
        if isinstance(env_or_data, TransitionData):
            self._check_layout(env_or_data.layout, env_or_data.task_id or "the data")
            return env_or_data, None
        check_int(steps, "steps", low=1, what="random-policy env steps to collect")
        seed = self.seed if seed is None else seed
        vec_env = self._make_vec_env(env_or_data, seed=seed)
        task_id = task_id_of(env_or_data, vec_env, default="unseen-task")
        self._check_layout(get_layout(vec_env), task_id)  # a clear error before spending time on collection
        if self.verbose >= 1:
            print(f"Transfer: collecting {steps} random-policy steps on {task_id}")
        return collect_random_transitions(vec_env, steps, seed=seed, progress_bar=progress_bar, task_id=task_id), vec_env

    def _infer(
        self,
        data: TransitionData,
        seed: int | None,
        n_updates: int | None,
        progress_bar: bool,
        overrides: dict[str, Any] | None = None,
    ) -> TaskRepresentation:
        check_optional_dict(overrides, "transfer_kwargs")
        t, p = full_group("transfer_kwargs", {**self.transfer_kwargs, **(overrides or {})}), self.phase1_kwargs
        n_updates = t["updates"] if n_updates is None else check_int(n_updates, "n_updates", low=1, what="steps on mu")
        source_zs = {task_id: info.z for task_id, info in self.task_registry.items() if info.is_source}
        if self.verbose >= 1:
            print(f"Transfer: inferring mu over {len(source_zs)} sources ({n_updates} steps)")
        return fit_task_weights(
            self.explainer,
            data,
            source_zs,
            n_updates=n_updates,
            lr=t["learning_rate"],
            lambda_h=t["lambda_h"],
            lambda1=p["lambda1"],
            lambda2=p["lambda2"],
            lambda_loc=t["lambda_loc"],
            source_data=self._source_samples(source_zs),
            task_id=data.task_id,
            progress_bar=progress_bar,
            seed=self.seed if seed is None else seed,
        )

    def _source_samples(self, source_zs: dict[str, np.ndarray]) -> dict[str, TransitionData] | None:
        """Source samples for the per-source errors; after ``load`` they are collected again (a few thousand steps)."""
        for task_id in [task_id for task_id in source_zs if task_id not in self._source_data]:
            try:
                vec_env = self._make_vec_env(task_id, seed=self.seed)
            except Exception as e:  # a source given as an object cannot be rebuilt from its id
                warnings.warn(f"no per-source error for {task_id!r}: cannot rebuild the task ({e})")
                continue
            self._source_data[task_id] = collect_random_transitions(
                vec_env, SOURCE_ERROR_SAMPLES, seed=self.seed, task_id=task_id
            )
            vec_env.close()
        return {k: v for k, v in self._source_data.items() if k in source_zs} or None

    # -- saving ---------------------------------------------------------------------------------
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_source_data", "explainer"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return ([*state_dicts, "explainer"] if self.explainer is not None else state_dicts), variables

    def _after_load(self) -> None:
        super()._after_load()
        self._source_data = {}

    def _run_state(self, extra: dict[str, Any] | None, buffers: bool = True) -> dict[str, Any]:
        # phase 1's source samples: adapt's per-source errors after a resume need not collect them again
        state = super()._run_state(extra, buffers)
        state["source_data"] = {k: transition_state(d) for k, d in self._source_data.items()}
        return state

    def _restore_run_state(self, tree: dict[str, Any], path: pathlib.Path) -> None:
        super()._restore_run_state(tree, path)
        self._source_data = {k: transition_from_state(d) for k, d in tree["source_data"].items()}
