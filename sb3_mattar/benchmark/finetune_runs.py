"""One run of the fine-tuning comparison (the paper's Section 4.2 and Figure 4), resumable.

A run builds its model (the transferred MATTAR policy, or a new one), evaluates it zero-shot, then trains it
on the target for ``spec.finetune_steps``. The training writes ``checkpoint.zip`` every
:func:`~sb3_mattar.benchmark.runs.checkpoint_interval_s` seconds (model, buffers, counters, RNG states, the
curve so far and the set-up's figures), so a run killed at any moment continues from there when started again,
and ends as the uninterrupted run does. The checkpoint is removed once the run's figures are computed.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_mattar.benchmark.profiles import METHODS
from sb3_mattar.benchmark.runs import (
    CHECKPOINT_FILE,
    EVAL_SEED_OFFSET,
    MODEL_FILE,
    LearningCurveCallback,
    ProgressFileCallback,
    adapt,
    checkpoint_interval_s,
    evaluate_task,
    load_model,
    new_model,
    resume_checkpoint,
    source_budget,
)
from sb3_mattar.benchmark.spec import RunSpec
from sb3_mattar.benchmark.throughput import CollectionTimer, collection_summary


def learn_on(model: Any, task: str, steps: int, callback: BaseCallback) -> None:
    """Fine-tune ``model`` on ``task`` for ``steps`` env steps, the task's z fixed (paper Section 4.2)."""
    model.learn(steps, callback=callback, env=task)  # a task registered by adapt() keeps its z


def register_z(model: Any, task: str, z: Sequence[float]) -> None:
    """Register ``task`` in ``model`` with a given representation ``z`` (not a source: z stays fixed)."""
    from sb3_mattar.common.tasks import get_layout, make_task_vec_env, task_episode_limit

    vec_env = make_task_vec_env(task, n_envs=1)
    try:
        model.register_task(
            task, np.asarray(z, dtype=np.float32), layout=get_layout(vec_env), episode_limit=task_episode_limit(vec_env)
        )
    finally:
        vec_env.close()


def _warn_if_init_differs(model: Any, kwargs: dict[str, Any], init_from: str) -> None:
    """A loaded model fine-tunes with the hyperparameters it was trained with, while the from-scratch runs take
    ``kwargs``: name every scalar setting the two do not share, so the comparison's terms are not a surprise."""
    differ = {
        key: (getattr(model, key), value)
        for key, value in kwargs.items()
        if isinstance(value, int | float | str | bool) and hasattr(model, key) and getattr(model, key) != value
    }
    if differ:
        listed = ", ".join(f"{key}={old!r} (from scratch: {new!r})" for key, (old, new) in sorted(differ.items()))
        warnings.warn(
            f"the model of {init_from} fine-tunes with its own {listed}; the from-scratch runs use the given "
            "settings. Train the models with the same --model-kwargs (or profile) for a like-for-like comparison",
            stacklevel=3,
        )


def _build(spec: RunSpec) -> tuple[Any, dict[str, Any] | None]:
    """The run's model before its training on the target, and (fine-tuning) the representation adapt() inferred."""
    target = spec.unseen[0]
    kwargs = dict(spec.model_kwargs)
    task_z = kwargs.pop("task_z", None)
    plain = RunSpec(**{**spec.to_dict(), "model_kwargs": kwargs})
    if spec.method == "finetune":
        if spec.init_from:
            model = load_model(os.path.join(spec.init_from, MODEL_FILE))
            _warn_if_init_differs(model, kwargs, spec.init_from)
        else:
            model = new_model(spec.sources, METHODS["mattar"], plain)
            remaining, per_task = source_budget(model, plain)
            model.learn(remaining, timesteps_per_task=per_task)
        rep = adapt(model, target, spec)
        # where the target's decay starts: None (runs made before the option) started it as on a new task
        model.finetune_initial_eps = model.exploration_initial_eps if spec.finetune_eps is None else spec.finetune_eps
        return model, rep
    if spec.method == "scratch_no_rep":
        return new_model([target], METHODS["no_task_rep"], plain), None
    if spec.method == "scratch_rep":
        if task_z is None:
            raise ValueError("a scratch_rep run needs the fine-tuning run's z in model_kwargs['task_z']")
        # The sources only give the model its architecture and registry; nothing is trained on them.
        model = new_model(spec.sources, METHODS["mattar"], plain)
        register_z(model, target, task_z)
        model.skip_phase1()  # z is given: no explainer for this policy
        return model, None
    raise ValueError(f"unknown fine-tuning variant {spec.method!r}: expected finetune, scratch_no_rep or scratch_rep")


def finetune_run(spec: RunSpec, folder: str) -> dict[str, Any]:
    """One curve of the fine-tuning comparison on the target task ``spec.unseen[0]``, resumable.

    - ``finetune``: MATTAR trained on the sources (or loaded from ``spec.init_from``), adapted to
      the target, then trained on it with its z fixed;
    - ``scratch_no_rep``: a new policy without task representation, trained on the target only;
    - ``scratch_rep``: a new policy with a z input, fed the fine-tuning run's z
      (``spec.model_kwargs["task_z"]``), trained on the target only.

    :return: ``{"curve": {"steps", "success": {target: [...]}}, "task_rep": ..., "timing_s": ...}``
    """
    from sb3_mattar.mattar.checkpoint import MATTARCheckpointCallback

    if spec.kind != "finetune":
        raise ValueError(f"finetune_run got a {spec.kind!r} run")
    target, eval_seed = spec.unseen[0], spec.seed + EVAL_SEED_OFFSET
    path = os.path.join(folder, CHECKPOINT_FILE)
    curve = LearningCurveCallback([target], spec.curve_every, spec.curve_episodes, eval_seed)
    timer = CollectionTimer(curve)
    model, saved = resume_checkpoint(spec, path, [target])
    if model is None:
        start = time.perf_counter()
        model, rep = _build(spec)
        setup_s = time.perf_counter() - start
        zero_shot = evaluate_task(model, target, spec.eval_episodes, eval_seed) if spec.method != "scratch_no_rep" else None
        saved = {"task_rep": rep, "zero_shot": zero_shot, "setup_s": setup_s, "learn_s": 0.0, "resumes": 0}
    else:
        curve.load_state(saved["curve"])
        timer.load_state(saved.get("collection", {}))
    start = time.perf_counter()

    def run_state() -> dict[str, Any]:
        state = {key: saved[key] for key in ("task_rep", "zero_shot", "setup_s", "resumes")}
        learn_s = saved["learn_s"] + time.perf_counter() - start
        return {
            "spec": spec.to_dict(),
            **state,
            "learn_s": learn_s,
            "curve": curve.state_dict(),
            "collection": timer.state_dict(),
        }

    checkpoint = MATTARCheckpointCallback(
        path, save_interval_s=checkpoint_interval_s(), save_on_training_end=False, extra=run_state
    )
    # the timer after the checkpoint: a checkpoint written at a rollout's start is not collection time
    callbacks = CallbackList([curve, ProgressFileCallback(folder, spec.finetune_steps, curve=curve), checkpoint, timer])
    if not saved["resumes"]:  # the loaded model's counter held its source training: the run's steps start at 0
        if spec.method == "scratch_no_rep":
            model.learn(spec.finetune_steps, callback=callbacks)
        else:
            learn_on(model, target, spec.finetune_steps, callbacks)
    elif model.num_timesteps < spec.finetune_steps:  # the checkpoint's model trains on the target already
        model.learn(spec.finetune_steps - model.num_timesteps, callback=callbacks, reset_num_timesteps=False)
    state = run_state()
    learn_s = state["learn_s"] - curve.eval_time_s
    final = evaluate_task(model, target, spec.eval_episodes, eval_seed)
    timing = {"setup": state["setup_s"], "learn": learn_s}
    figures = {"curve": curve.to_dict(), "task_rep": state["task_rep"], "zero_shot": state["zero_shot"], "final": final}
    if os.path.exists(path):
        os.remove(path)  # the buffers: not needed once the run's figures are computed
    return {
        **figures,
        "timing_s": timing,
        "resumes": state["resumes"],
        "throughput": collection_summary(model, timer, learn_s),
    }
