"""Collection throughput of a training run: env steps per second while collecting, and what collected them.

:class:`CollectionTimer` times MATTAR's rollouts (one rollout: ``n_envs`` episodes of one task, epsilon-
greedy policy steps and env steps); :func:`collection_summary` turns it into the ``throughput`` field of
a run's result, with the VecEnv class of every training task (``TeamVecEnv[SMAXCore]``: the batched JAX
SMAX core, one jitted call per vectorised step).
"""

from __future__ import annotations

import time
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv


def eval_seconds(curve: Any) -> float:
    """Seconds a learning-curve callback (anything with ``eval_time_s``; None: none) has spent evaluating."""
    return float(getattr(curve, "eval_time_s", 0.0)) if curve is not None else 0.0


class CollectionTimer(BaseCallback):
    """Wall-clock and env steps of every rollout, per training task.

    A rollout runs from ``on_rollout_start`` to ``on_rollout_end``; gradient updates run between two
    rollouts, so they are not in it, and learning-curve evaluations made inside it (``curve``) are
    taken out. Put it after a checkpoint callback in a ``CallbackList``, so that a checkpoint written
    at a rollout's start is not counted either. Each task's first rollout is also kept apart: it holds
    one-off costs such as JAX compiling the SMAX step when nothing stepped that env before (phase 1
    does for MATTAR; the ``w/o task rep.`` ablation has no phase 1).

    :param curve: the run's learning-curve callback (anything with an ``eval_time_s`` attribute), or None.
    """

    def __init__(self, curve: Any = None) -> None:
        super().__init__(verbose=0)
        self.curve = curve
        # task id -> [env steps, seconds, rollouts] of all its rollouts, and of all but its first
        self.tasks: dict[str, list[float]] = {}
        self.steady: dict[str, list[float]] = {}
        self._start: tuple[float, float, int] | None = None

    def _eval_s(self) -> float:
        return eval_seconds(self.curve)

    def _on_rollout_start(self) -> None:
        self._start = (time.perf_counter(), self._eval_s(), int(self.num_timesteps))

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self._start is None:
            return
        start, eval_s, steps = self._start
        self._start = None
        seconds = time.perf_counter() - start - (self._eval_s() - eval_s)
        runner = self.locals.get("runner")  # collect_rollout's locals: the task it stepped
        task = runner.info.task_id if runner is not None else "all"
        record = [int(self.num_timesteps) - steps, seconds, 1]
        if task in self.tasks:
            self.steady[task] = [a + b for a, b in zip(self.steady.get(task, [0, 0.0, 0]), record, strict=True)]
        self.tasks[task] = [a + b for a, b in zip(self.tasks.get(task, [0, 0.0, 0]), record, strict=True)]

    def state_dict(self) -> dict[str, Any]:
        """The counters so far (for a training checkpoint)."""
        return {"tasks": {k: list(v) for k, v in self.tasks.items()}, "steady": {k: list(v) for k, v in self.steady.items()}}

    def load_state(self, state: dict[str, Any]) -> None:
        """Continue the counters of :meth:`state_dict` (a resumed run)."""
        self.tasks = {k: list(v) for k, v in state.get("tasks", {}).items()}
        self.steady = {k: list(v) for k, v in state.get("steady", {}).items()}


def vec_env_name(vec_env: VecEnv) -> str:
    """A VecEnv's class, with its batched core when it has one: ``TeamVecEnv[SMAXCore]``, ``DummyVecEnv``."""
    name = type(vec_env).__name__
    core = getattr(vec_env, "core", None)
    return f"{name}[{type(core).__name__}]" if core is not None else name


def _rate(steps: float, seconds: float) -> float | None:
    return steps / seconds if seconds > 0 else None


def _totals(records: dict[str, list[float]]) -> dict[str, Any]:
    steps, seconds = sum(r[0] for r in records.values()), sum(r[1] for r in records.values())
    return {"env_steps": int(steps), "seconds": seconds, "env_steps_per_s": _rate(steps, seconds)}


def collection_summary(model: Any, timer: CollectionTimer, train_s: float | None) -> dict[str, Any]:
    """The ``throughput`` field of a run: how fast the training tasks were collected, and by what.

    :param model: the trained MATTAR model (its training tasks' VecEnvs are read).
    :param timer: the run's :class:`CollectionTimer`.
    :param train_s: the run's training wall-clock (phase 1, rollouts and updates; curve evaluations excluded).
    :return: ``{"vec_env": {task: class}, "n_envs", "collect": {"env_steps", "seconds", "env_steps_per_s"},
        "collect_steady": the same without each task's first rollout, "per_task": {task: {...}},
        "train_env_steps_per_s": env steps per second of training wall-clock}``
    """
    tasks = list(model.training_task_ids)
    return {
        "vec_env": {task: vec_env_name(model.get_task_env(task)) for task in tasks},
        "n_envs": int(model.n_envs),
        "collect": _totals(timer.tasks),
        "collect_steady": _totals(timer.steady),
        "per_task": {task: _totals({task: record}) for task, record in timer.tasks.items()},
        "train_env_steps_per_s": _rate(model.num_timesteps, train_s) if train_s else None,
    }


class TrainingClock(BaseCallback):
    """Wall-clock of the policy's training (phase 1 and learning-curve evaluations left out), with an optional cap.

    It starts at ``on_training_start``, which SB3 calls after MATTAR's phase 1, so a MATTAR run and a
    ``w/o task rep.`` run under the same cap train their policies for the same time.

    :param curve: the run's learning-curve callback (anything with an ``eval_time_s`` attribute), or None.
    :param limit_s: stop ``learn()`` once this many seconds are spent (None: never).
    :param spent_s: seconds spent before (a resumed run).
    """

    def __init__(self, curve: Any = None, limit_s: float | None = None, spent_s: float = 0.0) -> None:
        super().__init__(verbose=0)
        self.curve, self.limit_s, self.spent_s = curve, limit_s, float(spent_s)
        self._start: tuple[float, float] | None = None

    def _eval_s(self) -> float:
        return eval_seconds(self.curve)

    def _on_training_start(self) -> None:
        self._start = (time.perf_counter(), self._eval_s())

    def seconds(self) -> float:
        """Seconds of policy training so far, over every resumed part of the run."""
        if self._start is None:
            return self.spent_s
        start, eval_s = self._start
        return self.spent_s + time.perf_counter() - start - (self._eval_s() - eval_s)

    def reached(self) -> bool:
        """Whether the cap is spent."""
        return self.limit_s is not None and self.seconds() >= self.limit_s

    def _on_step(self) -> bool:
        return not self.reached()

    def _on_training_end(self) -> None:
        # freeze the clock: later calls (the result, the checkpoint) read the time learn() ended
        self.spent_s, self._start = self.seconds(), None
