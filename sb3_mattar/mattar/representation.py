"""MATTAR's task-representation side: phase 1 (explainer training) and transfer (``adapt``).

Kept apart from the value-decomposition learner in ``mattar.py``: this mixin owns the
representation explainer, the random-policy data and the tasks' inferred representations, and
talks to the learner only through its task registry (``register_task``, ``task_registry``).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from stable_baselines3.common.utils import configure_logger

from sb3_mattar.common.utils import task_episode_limit, task_id_of, task_layout, with_torch_threads
from sb3_mattar.common.validation import check_int
from sb3_mattar.mattar.explainer import (
    RepresentationExplainer,
    TransitionData,
    collect_random_transitions,
    train_explainer,
)
from sb3_mattar.mattar.explainer import infer_task_representation as infer_with_explainer
from sb3_mattar.mattar.task_rep import TaskRepresentation

# source samples kept to report the forward model's per-source error at transfer (Figure 3a)
_SOURCE_ERROR_SAMPLES = 4096
# phase 1's early stop: the held-out loss every REPR_EVAL_INTERVAL updates; an improvement is REPR_MIN_DELTA
REPR_EVAL_INTERVAL = 100
REPR_MIN_DELTA = 0.01


def _validation_steps(repr_steps: int) -> int:
    """Held-out random-policy steps per source for phase 1's validation loss: a tenth, 256 to 4096."""
    return int(min(4096, max(256, repr_steps // 10)))


class RepresentationMixin:
    """Phase 1 and transfer for :class:`~sb3_mattar.MATTAR` (see the class docstring for the parameters)."""

    explainer: RepresentationExplainer | None
    task_representations: dict[str, dict[str, Any]]

    # -- construction --------------------------------------------------------------------------
    def _setup_explainer(self) -> None:
        """Build the explainer (before training, and before ``load`` restores its weights)."""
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
        """SB3's set-up of ``learn()``, with phase 1 in front of it the first time.

        Phase 1 logs ``repr/*`` to the logger (and TensorBoard run) that phase 2 then uses.
        """
        if not self.use_task_rep or self.representation_ready:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        self._setup_representation(progress_bar=progress_bar, total_timesteps=total_timesteps)
        self.representation_ready = True
        custom, self._custom_logger = self._custom_logger, True  # SB3 would open a second run
        try:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        finally:
            self._custom_logger = custom

    def _setup_representation(self, progress_bar: bool = False, total_timesteps: int | None = None) -> None:
        """Phase 1: collect ``repr_steps`` random-policy steps per source task, train the explainer.

        The source z stay fixed (they were set at registration); only theta learns. Runs once, the
        first time ``learn()`` is called with ``use_task_rep=True``. A held-out set of random-policy
        steps per source (from a fresh copy of the task when it is given by id) gives the
        validation loss (``repr/val_loss``), which stops training early with ``repr_patience``.

        :param progress_bar: show progress bars (collection, explainer updates).
        :param total_timesteps: phase 2's budget, only to say that phase 1's is separate.
        """
        sources = [(task_id, runner) for task_id, runner in self._runners.items() if runner.info.is_source]
        if not sources:
            return
        n_val = _validation_steps(self.repr_steps)
        if self.verbose >= 1:
            print(
                f"Phase 1 (task representations): {len(sources)} source tasks x {self.repr_steps} random-policy steps "
                f"(+{n_val} held out), then {'at most ' if self.repr_patience else ''}{self.repr_updates} explainer "
                "updates. This budget is its own (repr_steps, repr_updates)"
                + (f": total_timesteps={total_timesteps} counts phase 2 only" if total_timesteps is not None else "")
            )
        logger = getattr(self, "_logger", None)  # None when phase 1 is run by hand, outside learn()
        start = time.perf_counter()
        datasets: dict[str, TransitionData] = {}
        validation: dict[str, TransitionData] = {}
        for k, (task_id, runner) in enumerate(self._runners.items()):
            if not runner.info.is_source:
                continue
            seed = None if self.seed is None else self.seed + 7919 + k
            datasets[task_id] = collect_random_transitions(
                runner.vec_env, self.repr_steps, seed=seed, progress_bar=progress_bar, task_id=task_id
            )
            validation[task_id] = self._validation_data(runner, task_id, n_val, None if seed is None else seed + 104729)
            # the VecEnv was stepped by the random policy: start fresh episodes for the policy
            runner.last_obs = None
        self._last_obs = None
        collect_s = time.perf_counter() - start
        if self.verbose >= 1:
            print(f"Phase 1: collected {len(datasets)} x {self.repr_steps} steps in {collect_s:.0f} s")
        zs = {task_id: self.task_registry[task_id].z for task_id in datasets}
        history = train_explainer(
            self.explainer,
            datasets,
            zs,
            n_updates=self.repr_updates,
            batch_size=self.repr_batch_size,
            lr=self.repr_learning_rate,
            lambda1=self.lambda1,
            lambda2=self.lambda2,
            logger=logger,
            progress_bar=progress_bar,
            seed=self.seed,
            eval_data=validation,
            eval_interval=REPR_EVAL_INTERVAL,
            patience=self.repr_patience,
            min_delta=REPR_MIN_DELTA,
            verbose=self.verbose,
        )
        self.repr_loss = {task_id: float(curve[-1]) for task_id, curve in history.items() if curve}
        self.repr_history = {
            "updates": history.n_updates,
            "stopped_early": history.stopped_early,
            "collect_seconds": collect_s,
            "train_seconds": history.seconds,
            "validation": [[update, losses] for update, losses in history.validation],
        }
        if self.verbose >= 1:
            how = "stopped early: validation loss converged" if history.stopped_early else "the full budget"
            print(f"Phase 1: {history.n_updates} explainer updates in {history.seconds:.0f} s ({how})")
            last = history.validation[-1][1] if history.validation else {}
            for task_id, loss in self.repr_loss.items():
                held_out = f", held out {last[task_id]:.4f}" if task_id in last else ""
                print(f"Phase 1: forward-model loss on {task_id}: {loss:.4f}{held_out}")
        self._source_data = {task_id: _subset(data, _SOURCE_ERROR_SAMPLES, self.seed) for task_id, data in datasets.items()}

    def _validation_data(self, runner: Any, task_id: str, n_steps: int, seed: int | None) -> TransitionData:
        """Held-out random-policy steps of a source: from a fresh copy of a task given by id (so the
        training VecEnv's episodes are those it would have without validation), else from its VecEnv."""
        if isinstance(runner.source, str):
            vec_env = self._make_vec_env(runner.source, seed=seed)
            try:
                return collect_random_transitions(vec_env, n_steps, seed=seed, task_id=task_id)
            finally:
                vec_env.close()
        return collect_random_transitions(runner.vec_env, n_steps, seed=seed, task_id=task_id)

    # -- transfer -------------------------------------------------------------------------------
    @with_torch_threads
    def infer_task_representation(
        self,
        env_or_data: Any,
        steps: int = 50_000,
        seed: int | None = None,
        n_updates: int | None = None,
        progress_bar: bool = False,
    ) -> TaskRepresentation:
        """Infer a task's representation z = sum_i mu_i z_i with the explainer frozen (paper Section 2.1).

        Minimises the forward model's prediction loss on the task's random-policy data plus
        ``lambda_h * H(mu)`` (entropy minimised: a sparse mu) plus ``lambda_loc * sum_i mu_i J(z_i)``
        (each source's weight charged with that source's own loss on the data; 0 gives the paper's
        objective, see :func:`~sb3_mattar.mattar.explainer.infer_task_representation`). Does not
        register the task (see :meth:`adapt`).

        :param env_or_data: the task (env id, TeamEnv, PettingZoo env, VecEnv) or its
            :class:`~sb3_mattar.mattar.explainer.TransitionData`.
        :param steps: random-policy env steps to collect when given an env.
        :param seed: seed of collection and inference (default: the model's).
        :param n_updates: optimisation steps on mu (default ``adapt_updates``).
        :param progress_bar: show progress bars of collection and inference (at ``verbose >= 1`` a
            line per stage is printed either way).
        :return: the :class:`TaskRepresentation` (``weights``, ``z``, ``loss_curve``, ``source_errors``).
        """
        data, _ = self._transfer_data(env_or_data, steps, seed, progress_bar)
        return self._infer(data, seed, n_updates, progress_bar)

    @with_torch_threads
    def adapt(
        self,
        env: Any,
        steps: int = 50_000,
        seed: int | None = None,
        n_updates: int | None = None,
        progress_bar: bool = False,
    ) -> TaskRepresentation:
        """Transfer to a (possibly unseen) task: collect, infer its z, register it for ``predict`` / ``evaluate``.

        The task is registered under its id with the inferred z (``task_rep="zero"`` feeds z = 0 to
        the policy instead, the paper's "0 task rep." ablation); the representation is kept in
        ``task_representations`` and saved with the model. A source task keeps its fixed z: its
        inferred representation is returned (useful as a check) but not registered.

        :param env: the task: env id, TeamEnv, PettingZoo env or VecEnv.
        :param steps: random-policy env steps to collect (paper: 50k).
        :param seed: seed of collection and inference (default: the model's).
        :param n_updates: optimisation steps on mu (default ``adapt_updates``).
        :param progress_bar: show progress bars of collection and inference (at ``verbose >= 1`` a
            line per stage is printed either way).
        :return: the :class:`TaskRepresentation`.
        """
        data, vec_env = self._transfer_data(env, steps, seed, progress_bar)
        rep = self._infer(data, seed, n_updates, progress_bar)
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

    # -- helpers ---------------------------------------------------------------------------------
    def _check_transfer_ready(self) -> None:
        if not self.use_task_rep:
            raise ValueError(
                "this model has use_task_rep=False (the 'w/o task rep.' ablation): there is no task representation "
                "to infer; evaluate the policy on the new task directly"
            )
        if not self.representation_ready:
            raise ValueError("the explainer is not trained yet: call learn() on the source tasks before adapt()")

    def _transfer_data(self, env_or_data: Any, steps: int, seed: int | None, progress_bar: bool) -> tuple[TransitionData, Any]:
        self._check_transfer_ready()
        seed = self.seed if seed is None else seed
        if isinstance(env_or_data, TransitionData):
            self._check_layout(env_or_data.layout, env_or_data.task_id or "the data")
            return env_or_data, None
        check_int(steps, "steps", low=1, what="random-policy env steps to collect")
        # an env instance gets copies when it can be rebuilt, else it runs alone (_make_vec_env)
        vec_env = self._make_vec_env(env_or_data, seed=seed)
        task_id = task_id_of(env_or_data, vec_env, default="unseen-task")
        # a clear error before spending time on collection
        self._check_layout(task_layout(vec_env), task_id)
        if self.verbose >= 1:
            print(f"Transfer: collecting {steps} random-policy steps on {task_id}")
        data = collect_random_transitions(vec_env, steps, seed=seed, progress_bar=progress_bar, task_id=task_id)
        return data, vec_env

    def _infer(self, data: TransitionData, seed: int | None, n_updates: int | None, progress_bar: bool) -> TaskRepresentation:
        n_updates = self.adapt_updates if n_updates is None else check_int(n_updates, "n_updates", low=1, what="steps on mu")
        source_zs = {task_id: info.z for task_id, info in self.task_registry.items() if info.is_source}
        if self.verbose >= 1:
            print(f"Transfer: inferring mu over {len(source_zs)} sources ({n_updates or self.adapt_updates} steps)")
        return infer_with_explainer(
            self.explainer,
            data,
            source_zs,
            n_updates=n_updates,
            lr=self.adapt_learning_rate,
            lambda_h=self.lambda_h,
            lambda1=self.lambda1,
            lambda2=self.lambda2,
            lambda_loc=self.lambda_loc,
            source_data=self._source_data_for_errors(source_zs),
            task_id=data.task_id,
            progress_bar=progress_bar,
            seed=self.seed if seed is None else seed,
        )

    def _source_data_for_errors(self, source_zs: Mapping[str, np.ndarray]) -> dict[str, TransitionData] | None:
        """Source samples for the per-source errors; after ``load`` they are collected again (a few thousand steps)."""
        missing = [task_id for task_id in source_zs if task_id not in self._source_data]
        for task_id in missing:
            try:
                vec_env = self._make_vec_env(task_id, seed=self.seed)
            except Exception as e:  # a source given as an object cannot be rebuilt from its id
                warnings.warn(f"no per-source error for {task_id!r}: cannot rebuild the task ({e})")
                continue
            self._source_data[task_id] = collect_random_transitions(
                vec_env, _SOURCE_ERROR_SAMPLES, seed=self.seed, task_id=task_id
            )
            vec_env.close()
        return {k: v for k, v in self._source_data.items() if k in source_zs} or None


def _subset(data: TransitionData, n: int, seed: int | None) -> TransitionData:
    """A random subset of ``n`` transitions (all of them if there are fewer)."""
    if len(data) <= n:
        return data
    idx = np.sort(np.random.default_rng(seed).choice(len(data), size=n, replace=False))
    fields = {}
    for name, value in vars(data).items():
        is_rows = isinstance(value, np.ndarray) and value.shape[:1] == (len(data),)
        fields[name] = value[idx] if is_rows else value
    return type(data)(**fields)


def infer_task_representation(model: Any, env_or_data: Any, steps: int = 50_000, **kwargs: Any) -> TaskRepresentation:
    """Infer a task's representation with a trained MATTAR model's frozen explainer.

    The functional form of :meth:`sb3_mattar.MATTAR.infer_task_representation` (which see);
    the task is not registered in the model (use ``model.adapt`` for that).

    :param model: a MATTAR model whose phase 1 has run.
    :param env_or_data: the task (env id, TeamEnv, PettingZoo env, VecEnv) or its transition data.
    :param steps: random-policy env steps to collect when given an env.
    :param kwargs: ``seed``, ``n_updates``, ``progress_bar``.
    """
    return model.infer_task_representation(env_or_data, steps=steps, **kwargs)
