"""What one benchmark run does with MATTAR: train, record learning curves, adapt, evaluate.

Two run functions (see :data:`sb3_mattar.benchmark.runner.RunFn`): :func:`transfer_run` (paper
Section 4.1, Tables 1 and 3-6) and :func:`finetune_run` (Section 4.2, Figure 4). Every call into
MATTAR's public API is in this module, in small functions, so an API change is fixed in one place.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_mattar.benchmark.profiles import METHODS, Method, get_method
from sb3_mattar.benchmark.spec import RunSpec, write_json
from sb3_mattar.benchmark.throughput import CollectionTimer, TrainingClock, collection_summary

MODEL_FILE = "model.zip"
TRAINED_FILE = "trained.json"
PROGRESS_FILE = "progress.json"
CHECKPOINT_FILE = "checkpoint.zip"
# Seconds between the training checkpoints of a run; the CLI's --checkpoint-every sets it, so that
# worker processes (local or Ray) see the same value.
CHECKPOINT_ENV = "SB3_MATTAR_CHECKPOINT_S"
DEFAULT_CHECKPOINT_S = 600.0
# the warm start: a checkpoint without buffers (MBs, not GBs), small enough to commit, so that a new machine
# can go on with a run whose full checkpoint was lost with the old one
WARM_START_FILE = "warm_start.zip"
WARM_START_ENV = "SB3_MATTAR_WARM_START_S"
DEFAULT_WARM_START_S = 3600.0
METRICS = ("success_rate", "mean_return", "mean_length")
# Offset of the evaluation envs' seeds, so evaluation never replays the training envs' episodes.
EVAL_SEED_OFFSET = 100_000
# Seeds between two learning-curve points' evaluation episodes (8 env copies take 8 seeds each).
CURVE_SEED_STRIDE = 1000
# The paper's mu objective (no locality term), compared on every MATTAR run whose own objective differs.
PAPER_OBJECTIVE = {"lambda_loc": 0.0}


def evaluate_task(model: Any, task: str, n_episodes: int, seed: int, z: np.ndarray | None = None) -> dict[str, float]:
    """Greedy evaluation of one task: success rate, mean return, mean length.

    :param model: a MATTAR model.
    :param task: gymnasium id of the task.
    :param n_episodes: episodes to run.
    :param seed: seed of the evaluation envs.
    :param z: representation to feed instead of the task's own (``0 task rep.``).
    """
    raw = model.evaluate(task, n_episodes=n_episodes, deterministic=True, z=z, seed=seed)
    return {key: float(raw[key]) for key in METRICS}


class LearningCurveCallback(BaseCallback):
    """Every ``every`` env steps, evaluate the model greedily on each task; keep success rates and returns.

    :param tasks: gymnasium ids of the tasks to evaluate.
    :param every: env steps between two points (0: no curve).
    :param n_episodes: episodes per task per point.
    :param seed: base seed of the evaluation envs. Point ``k`` plays its own episodes, seeded
        ``seed + CURVE_SEED_STRIDE * (k + 1)``: the points are independent samples, none replays the final
        evaluation's episodes (seeded ``seed``), and runs of one seed (the methods) share each point's episodes.
    :param stop_level: stop training once every task's success rate is at least this in the last two
        points (None: never).
    """

    def __init__(self, tasks: Sequence[str], every: int, n_episodes: int, seed: int, stop_level: float | None = None) -> None:
        super().__init__(verbose=0)
        self.tasks, self.every, self.n_episodes, self.seed = list(tasks), every, n_episodes, seed
        self.stop_level = stop_level
        self.steps: list[int] = []
        self.success: dict[str, list[float]] = {task: [] for task in self.tasks}
        # Mean returns beside the success rates: where nothing is won yet (SMAX at small budgets) the
        # return is the only figure that moves. None for points of a curve resumed from an older file.
        self.returns: dict[str, list[float | None]] = {task: [] for task in self.tasks}
        self.eval_time_s = 0.0
        self._next = every

    def point_seed(self, k: int) -> int:
        """Seed of the episodes of curve point ``k`` (0: the first)."""
        return self.seed + CURVE_SEED_STRIDE * (k + 1)

    def _record(self) -> None:
        start = time.perf_counter()
        # fresh episodes per point: with one set for all, the points were one sample read again and again
        seed = self.point_seed(len(self.steps))
        self.steps.append(int(self.num_timesteps))
        for task in self.tasks:
            metrics = evaluate_task(self.model, task, self.n_episodes, seed)
            self.success[task].append(metrics["success_rate"])
            self.returns[task].append(metrics["mean_return"])
        self.eval_time_s += time.perf_counter() - start

    def _on_training_start(self) -> None:
        # The first point is the policy before any update (fine-tuning: the transferred policy);
        # a resumed curve (load_state) already has it.
        if self.every and not self.steps:
            self._record()
            self._next = self.num_timesteps + self.every

    def _on_step(self) -> bool:
        if self.every and self.num_timesteps >= self._next:
            self._record()
            while self._next <= self.num_timesteps:
                self._next += self.every
        return not self.solved()

    def solved(self) -> bool:
        """Every task at ``stop_level`` or more in the last two points."""
        if self.stop_level is None or len(self.steps) < 2:
            return False
        return all(min(self.success[task][-2:]) >= self.stop_level for task in self.tasks)

    def _on_training_end(self) -> None:
        # Always end the curve at the final step count, so it reaches the final policy.
        if self.every and (not self.steps or self.steps[-1] < self.num_timesteps):
            self._record()

    def to_dict(self) -> dict[str, Any]:
        return {
            "steps": list(self.steps),
            "success": {t: list(v) for t, v in self.success.items()},
            "return": {t: list(v) for t, v in self.returns.items()},
        }

    def state_dict(self) -> dict[str, Any]:
        """The curve so far and the callback's counters (for a training checkpoint)."""
        return {**self.to_dict(), "eval_time_s": self.eval_time_s, "next": self._next}

    def load_state(self, state: dict[str, Any]) -> None:
        """Continue the curve of :meth:`state_dict` (a resumed run)."""
        self.steps = list(state["steps"])
        self.success = {task: list(state["success"][task]) for task in self.tasks}
        # checkpoints written before returns were kept have none: those points stay None
        old = state.get("return", {})
        self.returns = {task: list(old.get(task, [None] * len(self.steps))) for task in self.tasks}
        self.eval_time_s, self._next = float(state["eval_time_s"]), int(state["next"])


class ProgressFileCallback(BaseCallback):
    """Write ``{"steps", "total", "task_steps"}`` (the steps in all, the planned total, each training task's own steps)
    to ``progress.json`` now and then, for the grid's progress bar and ``benchmark status``.

    :param folder: the run's folder.
    :param total: env steps the training is planned to take in all.
    :param every: env steps between two writes.
    :param curve: a learning curve to write beside them (fine-tuning, whose checkpoint comes only every few minutes:
        ``benchmark status`` shows its last point).
    """

    def __init__(self, folder: str, total: int, every: int | None = None, curve: LearningCurveCallback | None = None) -> None:
        super().__init__(verbose=0)
        self.path, self.total, self.curve = os.path.join(folder, PROGRESS_FILE), total, curve
        self.every = every or max(1_000, total // 100)
        self._next = 0

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            progress: dict[str, Any] = {"steps": int(self.num_timesteps), "total": self.total}
            progress["task_steps"] = {task: int(n) for task, n in self.model.task_timesteps.items()}
            if self.curve is not None:
                progress["curve"] = self.curve.to_dict()
            write_json(self.path, progress)
            self._next = self.num_timesteps + self.every
        return True


# -- MATTAR calls --------------------------------------------------------------------------------


def new_model(tasks: Sequence[str], method: Method, spec: RunSpec) -> Any:
    """A fresh MATTAR model for ``tasks`` with the method's options and the run's overrides.

    A run's options are JSON: an optimizer class in ``policy_kwargs`` is named ``"module:qualname"`` (e.g.
    ``"torch.optim.rmsprop:RMSprop"``) and must be a torch optimizer.
    """
    import torch as th

    from sb3_mattar.common.serialization import resolve_class
    from sb3_mattar.mattar.mattar import MATTAR

    kwargs = {**method.kwargs, **spec.model_kwargs}
    policy_kwargs = kwargs.get("policy_kwargs") or {}
    if isinstance(policy_kwargs.get("optimizer_class"), str):
        optimizer = resolve_class(policy_kwargs["optimizer_class"], (th.optim.Optimizer,), "policy_kwargs['optimizer_class']")
        kwargs["policy_kwargs"] = {**policy_kwargs, "optimizer_class": optimizer}
    return MATTAR("PINPolicy", list(tasks), seed=spec.seed, verbose=0, **kwargs)


def source_budget(model: Any, spec: RunSpec) -> tuple[int, int | None]:
    """``learn``'s budgets for the training on the sources: env steps still to collect in all, and each task's own.

    Without a cap in all (``spec.timesteps`` None) the steps in all are the most the budgets per task let the
    tasks collect, so that only each task's own budget ends it: a task stops at the end of the rollout that
    reaches its budget, and a rollout (``n_envs`` episodes of one task) takes at most ``n_envs x episode_limit``
    steps. (A cap of exactly ``n_sources x timesteps_per_task`` would end the last task short of its budget by
    the steps the others' last rollouts took past theirs.)

    :return: ``(remaining, timesteps_per_task)``; both count from the model's own counters, so a resumed run
        goes on where its checkpoint stopped.
    """
    per_task = spec.timesteps_per_task
    if spec.timesteps is not None:
        total = spec.timesteps
    else:
        tasks = model.training_task_ids
        total = sum(per_task + model.get_task_env(t).num_envs * model.get_task(t).episode_limit for t in tasks)
    return total - model.num_timesteps, per_task


def budget_left(model: Any, spec: RunSpec) -> bool:
    """Whether the training on the sources has steps left to collect, in all and on some task."""
    remaining, per_task = source_budget(model, spec)
    return remaining > 0 and (per_task is None or any(n < per_task for n in model.task_timesteps.values()))


def network_settings(model: Any) -> dict[str, Any] | None:
    """The network a run trained (PINPolicy's sizes and inputs): a table must not mix networks silently,
    e.g. runs of one grid made before and after a library default changed."""
    settings = getattr(model.policy, "net_kwargs", None)
    return None if settings is None else {"policy": type(model.policy).__name__, **settings}


def load_model(path: str) -> Any:
    from sb3_mattar.mattar.mattar import MATTAR

    return MATTAR.load(path)


def adapt(model: Any, task: str, spec: RunSpec) -> dict[str, Any]:
    """Infer an unseen task's representation (paper: 50k steps, explainer frozen); return it as a dict."""
    return model.adapt(task, steps=spec.adapt_steps, seed=spec.seed).to_dict()


def adapt_both_objectives(model: Any, task: str, spec: RunSpec) -> tuple[dict[str, Any], dict[str, Any]]:
    """Adapt with the model's objective and infer z with the paper's (``lambda_loc=0``), on the same samples.

    :return: the registered representation and the paper objective's one (not registered), as dicts.
    """
    data = model.collect_transfer_data(task, steps=spec.adapt_steps, seed=spec.seed)
    rep = model.adapt(data, seed=spec.seed).to_dict()
    paper = model.infer_task_representation(data, seed=spec.seed, transfer_kwargs=PAPER_OBJECTIVE).to_dict()
    return rep, paper


def _z_if_unknown(model: Any, task: str) -> np.ndarray | None:
    """None for a task the model knows (its own z is used), else a zero z so evaluate() accepts it."""
    return None if task in model.task_ids else np.zeros(model.task_rep_dim, dtype=np.float32)


# -- transfer (Section 4.1) ----------------------------------------------------------------------


def transfer_run(spec: RunSpec, folder: str) -> dict[str, Any]:
    """Train one method on the sources, adapt to each unseen task, evaluate zero-shot on every task.

    A ``mattar`` run also yields the ``0 task rep.`` row: the paper's ablation is the *same*
    trained MATTAR model with z = 0 fed to the policy at test time (on source and unseen tasks;
    paper Section 4.1 and Tables 1-5), so it needs no training of its own.

    :return: ``{"eval": {method: {task: metrics}}, "task_reps": {unseen: rep}, "curve": ...,
        "timing_s": ...}``
    """
    method = get_method(spec.method)
    if spec.kind != "transfer":
        raise ValueError(f"transfer_run got a {spec.kind!r} run")
    eval_seed = spec.seed + EVAL_SEED_OFFSET
    trained = _load_trained(spec, folder)
    if trained is None:
        model, trained = train_on_sources(spec, method, folder)
    else:
        model = load_model(os.path.join(folder, MODEL_FILE))
    timing = dict(trained["timing_s"])

    start = time.perf_counter()
    compare = method.key == "mattar" and model.transfer_kwargs["lambda_loc"] != PAPER_OBJECTIVE["lambda_loc"]
    reps, paper_reps = {}, {}
    for task in spec.unseen if method.adapts else ():
        if compare:
            reps[task], paper_reps[task] = adapt_both_objectives(model, task, spec)
        else:
            reps[task] = adapt(model, task, spec)
    timing["adapt"] = time.perf_counter() - start

    start = time.perf_counter()
    tasks = list(spec.sources) + list(spec.unseen)
    zero = np.zeros(model.task_rep_dim, dtype=np.float32)
    # Without task representation an unseen task is evaluated as it is; the policy ignores z.
    evals = {method.key: {t: evaluate_task(model, t, spec.eval_episodes, eval_seed, z=_z_if_unknown(model, t)) for t in tasks}}
    if method.key == "mattar":
        evals["zero_task_rep"] = {t: evaluate_task(model, t, spec.eval_episodes, eval_seed, z=zero) for t in tasks}
    timing["eval"] = time.perf_counter() - start
    objectives = None
    if paper_reps:
        z_of = {t: np.asarray(rep["z"], dtype=np.float32) for t, rep in paper_reps.items()}
        paper_eval = {t: evaluate_task(model, t, spec.eval_episodes, eval_seed, z=z) for t, z in z_of.items()}
        # the same model, samples and evaluation episodes: only mu's objective differs
        objectives = {
            "own": {"transfer_kwargs": dict(model.transfer_kwargs)},
            "paper": {"transfer_kwargs": dict(PAPER_OBJECTIVE), "task_reps": paper_reps, "eval": paper_eval},
        }
    return {
        "eval": evals,
        "task_reps": reps,
        "objectives": objectives,
        "curve": trained["curve"],
        "network": network_settings(model),
        "timing_s": timing,
        "throughput": trained.get("throughput"),
        "num_timesteps": trained["num_timesteps"],
        # a trained.json without the counts per task gives None
        "task_timesteps": trained.get("task_timesteps"),
        "task_updates": trained.get("task_updates"),
    }


def checkpoint_interval_s() -> float:
    """Seconds between two training checkpoints: ``$SB3_MATTAR_CHECKPOINT_S``, else 600."""
    return _interval_s(CHECKPOINT_ENV, DEFAULT_CHECKPOINT_S)


def warm_start_interval_s() -> float:
    """Seconds between two warm-start checkpoints (no buffers): ``$SB3_MATTAR_WARM_START_S``, else 3600."""
    return _interval_s(WARM_START_ENV, DEFAULT_WARM_START_S)


def _interval_s(name: str, default: float) -> float:
    text = os.environ.get(name)
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise ValueError(f"${name} must be a number of seconds > 0, got {text!r}")
    return value


def train_on_sources(spec: RunSpec, method: Method, folder: str) -> tuple[Any, dict[str, Any]]:
    """Train ``method`` on the sources for the spec's budget (``timesteps`` in all, ``timesteps_per_task`` each, or
    both), resumably; save the model and ``trained.json``.

    Every :func:`checkpoint_interval_s` seconds ``checkpoint.zip`` gets the whole training state
    (:meth:`MATTAR.save_checkpoint`: model, optimizer, targets, buffers, counters, RNG states) with
    the learning curve and the clock so far, written atomically. A rerun after a kill continues from
    it, so the run loses at most one interval, and its result equals the uninterrupted run's.

    Every :func:`warm_start_interval_s` seconds ``warm_start.zip`` gets the same without the buffers (a few MB: it
    can be committed). A rerun that finds no ``checkpoint.zip`` (a new machine) goes on from it: the buffers refill
    from new episodes, and ``trained.json`` counts it in ``warm_starts``. Both files are removed once the trained
    model is saved.

    :return: the trained model and the ``trained.json`` content.
    """
    from sb3_mattar.mattar.checkpoint import MATTARCheckpointCallback

    path, warm_path = os.path.join(folder, CHECKPOINT_FILE), os.path.join(folder, WARM_START_FILE)
    curve = LearningCurveCallback(
        spec.sources, spec.curve_every, spec.curve_episodes, spec.seed + EVAL_SEED_OFFSET, spec.stop_when_solved
    )
    timer = CollectionTimer(curve)
    model, saved = resume_checkpoint(spec, path, spec.sources)
    if model is None and not os.path.exists(path):
        model, saved = resume_checkpoint(spec, warm_path, spec.sources)
        if model is not None:
            saved["warm_starts"] = int(saved.get("warm_starts", 0)) + 1
    if model is None:
        model, saved = new_model(spec.sources, method, spec), {"elapsed_s": 0.0, "resumes": 0}
    else:
        curve.load_state(saved["curve"])
        timer.load_state(saved.get("collection", {}))
    clock = TrainingClock(curve, spec.max_train_s, saved.get("policy_train_s", 0.0))
    start = time.perf_counter()

    def run_state() -> dict[str, Any]:
        elapsed = saved["elapsed_s"] + time.perf_counter() - start
        state = {"spec": spec.to_dict(), "curve": curve.state_dict(), "elapsed_s": elapsed, "resumes": saved["resumes"]}
        state["warm_starts"] = saved.get("warm_starts", 0)
        return {**state, "collection": timer.state_dict(), "policy_train_s": clock.seconds()}

    checkpoint = MATTARCheckpointCallback(
        path, save_interval_s=checkpoint_interval_s(), save_on_training_end=False, extra=run_state
    )
    warm_start = MATTARCheckpointCallback(
        warm_path, save_interval_s=warm_start_interval_s(), save_on_training_end=False, extra=run_state, buffers=False
    )
    if budget_left(model, spec) and not curve.solved() and not clock.reached():
        remaining, per_task = source_budget(model, spec)
        # the timer after the checkpoint: a checkpoint written at a rollout's start is not collection time
        progress = ProgressFileCallback(folder, spec.planned_timesteps)
        callbacks = CallbackList([curve, progress, checkpoint, warm_start, timer, clock])
        reset = model.num_timesteps == 0
        model.learn(remaining, callback=callbacks, reset_num_timesteps=reset, timesteps_per_task=per_task)
    state = run_state()
    train_s = state["elapsed_s"] - curve.eval_time_s
    trained = {
        "spec": spec.to_dict(),
        "curve": curve.to_dict(),
        # train: phase 1 and the policy's training; policy_train: the policy's alone (what max_train_s caps)
        "timing_s": {"train": train_s, "curve_eval": curve.eval_time_s, "policy_train": clock.seconds()},
        "throughput": collection_summary(model, timer, train_s),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        # each source's own env steps and the updates its batches took part in (the budget per task counts the steps)
        "task_timesteps": {task: int(n) for task, n in model.task_timesteps.items()},
        "task_updates": {task: int(n) for task, n in model.task_updates.items()},
        "buffer_episodes": {task: len(model.get_task_buffer(task)) for task in spec.sources},
        "resumes": state["resumes"],
        # resumes from a warm start: the buffers were refilled from new episodes
        "warm_starts": state["warm_starts"],
        "stopped_when_solved": curve.solved(),
        "stopped_by_time_cap": clock.reached(),
    }
    model.save(os.path.join(folder, MODEL_FILE))
    # if adapting or evaluating fails, a rerun starts from the trained model
    write_json(os.path.join(folder, TRAINED_FILE), trained)
    for done in (path, warm_path):
        if os.path.exists(done):
            os.remove(done)
    return model, trained


def resume_checkpoint(spec: RunSpec, path: str, tasks: Sequence[str]) -> tuple[Any, dict[str, Any]]:
    """The model and run state of the training checkpoint at ``path`` when it is this spec's, else ``(None, {})``.

    A checkpoint of another spec (the run's settings changed) is not resumed, and not lost either: it is
    renamed ``checkpoint.stale-<time>.zip`` beside it, with a warning that names what differs.

    :param tasks: the tasks the checkpointed model trains on (its envs are built again).
    """
    from sb3_mattar.mattar.mattar import MATTAR

    if not os.path.exists(path):
        return None, {}
    # the spec alone first: loading a checkpoint means reading its buffers, GBs at the paper's budget
    saved = dict(MATTAR.read_checkpoint_extra(path) or {})
    if saved.get("spec") != spec.to_dict():
        _set_aside(path, saved.get("spec"), spec.to_dict())
        return None, {}
    model = MATTAR.load_checkpoint(path, env=list(tasks))
    saved = dict(model.checkpoint_extra or {})
    saved["resumes"] = int(saved["resumes"]) + 1
    return model, saved


def _set_aside(path: str, old: Any, new: dict[str, Any]) -> None:
    """Rename a checkpoint of another spec so the new run cannot overwrite it; warn with the keys that differ."""
    stem, ext = os.path.splitext(path)
    kept = f"{stem}.stale-{time.strftime('%Y%m%d-%H%M%S')}{ext}"
    os.replace(path, kept)
    old = old if isinstance(old, dict) else {}
    differ = sorted(key for key in set(old) | set(new) if old.get(key) != new.get(key))
    warnings.warn(
        f"{path} is the checkpoint of another run spec (differs in: {', '.join(differ) or 'everything'}); "
        f"the run starts anew and the old checkpoint is kept as {kept} (delete it if you do not need it)",
        stacklevel=3,
    )


def _load_trained(spec: RunSpec, folder: str) -> dict[str, Any] | None:
    """The training checkpoint of this exact run in ``folder`` (model saved, curve recorded), or None."""
    path = os.path.join(folder, TRAINED_FILE)
    if not (os.path.exists(path) and os.path.exists(os.path.join(folder, MODEL_FILE))):
        return None
    with open(path) as f:
        trained = json.load(f)
    return trained if trained.get("spec") == spec.to_dict() else None


def methods_to_train(rows: Sequence[str]) -> list[str]:
    """The runs needed for the table rows ``rows``: ``0 task rep.`` comes from the ``mattar`` runs."""
    keys = [get_method(row).key for row in rows]
    return [key for key in METHODS if key in keys and key != "zero_task_rep"] + (
        ["mattar"] if "zero_task_rep" in keys and "mattar" not in keys else []
    )
