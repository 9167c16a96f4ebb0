"""MATTAR's hyperparameters: the grouped phase-1 and transfer settings, and the checks of every knob.

A check runs when a model is built and again when one is loaded, so a saved file with an edited
value is refused too; each ValueError names the knob, its allowed range and the value given.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.utils import check_n_threads
from sb3_mattar.common.validation import (
    check_bool,
    check_choice,
    check_int,
    check_number,
    check_optional_dict,
    check_schedule_or_number,
)

if TYPE_CHECKING:
    from sb3_mattar.mattar.mattar import MATTAR
    from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition

TASK_REPS = ("learned", "zero")
UPDATE_SCHEDULES = ("per_task", "summed")
UPDATE_UNITS = ("episode", "step")
TASK_ORDERS = ("round_robin", "shuffled")
EXPLORATION_SCHEDULES = ("per_task", "global")
TARGET_UPDATE_SCHEDULES = ("per_task", "global")
OPTIMIZER_STATES = ("shared", "per_task")


@dataclasses.dataclass(frozen=True)
class Phase1Config:
    """Phase 1 (paper Section 2.1): the explainer trained on the sources' random-policy data.

    Given as ``MATTAR(..., phase1_kwargs=dict(steps=20_000, updates=700))``. Its budget is its own:
    ``learn(total_timesteps)`` counts phase 2 only.
    """

    steps: int = 50_000
    """Random-policy env steps collected per source task (the paper's 50k)."""
    updates: int = 700
    """Explainer updates (at most, with ``patience``); each sums the loss over all sources."""
    patience: int | None = None
    """With an int, stop after that many held-out measurements (every 100 updates) in a row without a 1%
    gain on the best; None always runs ``updates`` (mu can still move while the held-out loss is flat)."""
    batch_size: int = 256
    """Transitions per source task per update."""
    learning_rate: float = 1e-3
    """Adam learning rate of the explainer."""
    lambda1: float = 1.0
    """Weight of the next-observation error in the forward-model loss J (also at transfer)."""
    lambda2: float = 10.0
    """Weight of the reward error in J (also at transfer)."""


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """Transfer (paper Section 2.1): mu fitted on an unseen task's random-policy data, explainer frozen.

    Given as ``MATTAR(..., transfer_kwargs=dict(lambda_loc=0.0))``. The objective is
    ``J(sum_i mu_i z_i) + lambda_h H(mu) + lambda_loc sum_i mu_i J(z_i)``
    (:func:`~sb3_mattar.mattar.losses.transfer_objective`).
    """

    updates: int = 300
    """Adam steps on mu's logits."""
    learning_rate: float = 0.05
    """Adam learning rate of mu's logits."""
    lambda_h: float = 0.1
    """Weight of mu's entropy; positive *minimises* it (a sparse mu), negative spreads mu."""
    lambda_loc: float = 1.0
    """Weight of the locality term ``sum_i mu_i J(z_i)`` (0: the paper's objective)."""


_CONFIGS = {"phase1_kwargs": Phase1Config, "transfer_kwargs": TransferConfig}


def full_group(group: str, values: Any) -> dict[str, Any]:
    """A group's settings with every field, defaults filled in; a ValueError names an unknown key."""
    check_optional_dict(values, group)
    config = _CONFIGS[group]
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(values or {}) - fields)
    if unknown:
        raise ValueError(f"{group} has no setting {unknown}; its settings are {sorted(fields)} ({config.__name__})")
    return dataclasses.asdict(config(**(values or {})))


def validate_learner(model: MultiTaskValueDecomposition) -> None:
    """Check the value-decomposition learner's hyperparameters."""
    check_schedule_or_number(model.learning_rate, "learning_rate")
    check_int(model.buffer_size, "buffer_size", low=1, what="episodes kept per task")
    check_int(model.batch_size, "batch_size", low=1, what="episodes sampled per task per update")
    if model.buffer_size < model.batch_size:
        raise ValueError(
            f"buffer_size={model.buffer_size} is smaller than batch_size={model.batch_size}: a buffer could never hold "
            "a batch, so no update would ever happen; use buffer_size >= batch_size"
        )
    if model.batch_agents is not None:
        check_int(model.batch_agents, "batch_agents", low=1, what="agent-episodes per task per update")
    check_number(model.gamma, "gamma", 0.0, 1.0, what="the discount factor")
    check_int(model.target_update_interval, "target_update_interval", low=1, what="episodes between target updates")
    check_number(model.exploration_initial_eps, "exploration_initial_eps", 0.0, 1.0)
    check_number(model.exploration_final_eps, "exploration_final_eps", 0.0, 1.0)
    check_int(model.exploration_steps, "exploration_steps", low=0, what="env steps of the epsilon decay")
    check_number(model.max_grad_norm, "max_grad_norm", low=0.0, low_open=True, allow_inf=True, what="inf: no clipping")
    check_number(
        model.gradient_steps, "gradient_steps", low=0.0, low_open=True, what="updates per collected episode, e.g. 0.5 or 2"
    )
    check_int(model.n_envs, "n_envs", low=1, what="parallel copies of each task")
    check_choice(model.update_schedule, "update_schedule", UPDATE_SCHEDULES)
    check_choice(model.update_unit, "update_unit", UPDATE_UNITS)
    check_choice(model.task_order, "task_order", TASK_ORDERS)
    check_choice(model.exploration_schedule, "exploration_schedule", EXPLORATION_SCHEDULES)
    check_choice(model.target_update_schedule, "target_update_schedule", TARGET_UPDATE_SCHEDULES)
    check_choice(model.optimizer_state, "optimizer_state", OPTIMIZER_STATES)
    if model.optimizer_state == "per_task" and model.update_schedule != "per_task":
        raise ValueError(
            "optimizer_state='per_task' needs update_schedule='per_task' (a summed update mixes every task's "
            f"gradient, so no task owns its moments), got update_schedule={model.update_schedule!r}"
        )
    check_number(model.td_lambda, "td_lambda", 0.0, 1.0, what="0: one-step targets, 1: Monte Carlo returns")
    check_bool(model.timeout_as_terminal, "timeout_as_terminal")
    check_choice(model.task_rep, "task_rep", TASK_REPS)
    check_bool(model.use_task_rep, "use_task_rep")
    check_int(model.task_rep_dim, "task_rep_dim", low=1, what="dimension of z, >= the number of source tasks")
    check_choice(model.obs_dtype, "obs_dtype", ("float32", "float16"))
    if model.vec_env_cls is not None and not (isinstance(model.vec_env_cls, type) and issubclass(model.vec_env_cls, VecEnv)):
        raise ValueError(f"vec_env_cls must be a VecEnv class (e.g. SubprocVecEnv) or None, got {model.vec_env_cls!r}")
    check_optional_dict(model.env_kwargs, "env_kwargs")
    check_optional_dict(model.policy_kwargs, "policy_kwargs")
    check_int(model._stats_window_size, "stats_window_size", low=1, what="episodes averaged in the statistics")
    check_int(model.verbose, "verbose", low=0, high=2)
    check_n_threads(model.n_threads)
    if model.seed is not None:
        check_int(model.seed, "seed", low=0)


def validate_representation(model: MATTAR) -> None:
    """Check MATTAR's phase-1 and transfer settings and the explainer's constructor arguments."""
    p = full_group("phase1_kwargs", model.phase1_kwargs)
    check_int(p["steps"], "phase1_kwargs['steps']", low=1, what="random-policy steps per source task in phase 1")
    check_int(p["updates"], "phase1_kwargs['updates']", low=1, what="explainer training steps in phase 1")
    if p["patience"] is not None:
        check_int(p["patience"], "phase1_kwargs['patience']", low=1, what="or None: held-out losses without a 1% gain")
    check_int(p["batch_size"], "phase1_kwargs['batch_size']", low=1, what="transitions per source task per step")
    check_number(p["learning_rate"], "phase1_kwargs['learning_rate']", low=0.0, low_open=True)
    check_number(p["lambda1"], "phase1_kwargs['lambda1']", low=0.0, what="weight of the observation error")
    check_number(p["lambda2"], "phase1_kwargs['lambda2']", low=0.0, what="weight of the reward error")
    t = full_group("transfer_kwargs", model.transfer_kwargs)
    check_int(t["updates"], "transfer_kwargs['updates']", low=1, what="optimisation steps on mu")
    check_number(t["learning_rate"], "transfer_kwargs['learning_rate']", low=0.0, low_open=True)
    check_number(t["lambda_h"], "transfer_kwargs['lambda_h']", what="weight of the entropy of mu; negative spreads mu")
    check_number(t["lambda_loc"], "transfer_kwargs['lambda_loc']", low=0.0, what="weight of the locality term")
    check_optional_dict(model.explainer_kwargs, "explainer_kwargs")
    if model.finetune_initial_eps is not None:
        check_number(model.finetune_initial_eps, "finetune_initial_eps", 0.0, 1.0, what="or None: exploration_final_eps")
