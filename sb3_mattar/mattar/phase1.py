"""Phase 1 (paper Section 2.1): training the representation explainer on the source tasks' random-policy data."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.progress import progress
from sb3_mattar.common.validation import (
    check_finite_loss,
    check_int,
    check_number,
)
from sb3_mattar.mattar.explainer import RepresentationExplainer, prediction_error
from sb3_mattar.mattar.transitions import TensorDict, TransitionData, collect_random_transitions


@dataclasses.dataclass
class ExplainerHistory(Mapping):
    """What :func:`train_explainer` did; reads as ``source id -> training loss of every update``.

    :param train: source id -> the training loss of every update.
    :param validation: ``(update, {source id: validation loss})`` at every evaluation.
    :param stopped_early: whether training stopped on a converged validation loss before ``n_updates``.
    :param seconds: wall-clock time of the training loop.
    """

    train: dict[str, list[float]]
    validation: list[tuple[int, dict[str, float]]] = dataclasses.field(default_factory=list)
    stopped_early: bool = False
    seconds: float = dataclasses.field(default=0.0, compare=False)

    @property
    def n_updates(self) -> int:
        """Updates done."""
        return len(next(iter(self.train.values()), []))

    @property
    def best_validation(self) -> tuple[int, dict[str, float]] | None:
        """The evaluation with the lowest total validation loss, or None without validation data."""
        return min(self.validation, key=lambda entry: sum(entry[1].values()), default=None)

    def __getitem__(self, task_id: str) -> list[float]:
        return self.train[task_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self.train)

    def __len__(self) -> int:
        return len(self.train)


def train_explainer(
    explainer: RepresentationExplainer,
    datasets: Mapping[str, TransitionData],
    zs: Mapping[str, np.ndarray],
    n_updates: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    lambda1: float = 1.0,
    lambda2: float = 10.0,
    logger: Logger | None = None,
    progress_bar: bool = False,
    seed: int | None = None,
    max_grad_norm: float = 10.0,
    log_interval: int = 100,
    eval_data: Mapping[str, TransitionData] | None = None,
    eval_interval: int = 100,
    patience: int | None = None,
    min_delta: float = 0.01,
    verbose: int = 0,
) -> ExplainerHistory:
    """Train theta on all source tasks at once; each task's z stays fixed (paper Section 2.1).

    Every update draws ``batch_size`` transitions from each source task and minimises the sum of
    the per-task losses ``J(theta) = sum_i J_{S_i}(theta)``.

    Early stopping: with ``eval_data`` the loss on it (the same sum over sources) is measured every
    ``eval_interval`` updates, and with ``patience`` training stops once ``patience`` evaluations in
    a row have not improved on the best one by a fraction ``min_delta``; ``n_updates`` stays the
    upper bound.

    :param explainer: the explainer to train (in place).
    :param datasets: source id -> random-policy transitions.
    :param zs: source id -> fixed representation z_i ``[task_rep_dim]``.
    :param n_updates: gradient steps (at most, with early stopping).
    :param batch_size: transitions per task per update.
    :param lr: Adam learning rate.
    :param lambda1: weight of the observation error.
    :param lambda2: weight of the reward error.
    :param logger: SB3 logger: ``repr/loss`` and ``repr/loss_<task_id>`` (mean over the last
        ``log_interval`` updates) and ``repr/updates`` are dumped every ``log_interval`` updates,
        ``repr/val_loss`` and ``repr/val_loss_<task_id>`` at every evaluation.
    :param progress_bar: show a progress bar (with the latest losses).
    :param seed: seeds the minibatch sampling.
    :param max_grad_norm: gradient-norm clip.
    :param log_interval: updates between two logger dumps.
    :param eval_data: source id -> held-out transitions for the validation loss (None: no validation).
    :param eval_interval: updates between two validation losses.
    :param patience: evaluations without improvement before stopping (None: never stop early).
    :param min_delta: relative improvement of the total validation loss that counts as one.
    :param verbose: 1 prints how long the remaining updates will take, measured on the first ones.
    :return: the :class:`ExplainerHistory` (per-source training curves, validation losses).
    """
    _check_training_inputs(
        explainer, datasets, zs, n_updates, batch_size, lr, max_grad_norm, eval_data, eval_interval, patience
    )
    rng = np.random.default_rng(seed)
    groups = _layout_groups(datasets, zs, explainer.own_state_flag.device)
    optimizer = th.optim.Adam(explainer.parameters(), lr=lr)
    history = ExplainerHistory(train={k: [] for k in datasets})
    stop = _EarlyStop(patience, min_delta)
    explainer.train()
    bar = progress(n_updates, progress_bar, "phase 1: explainer updates")
    start = time.perf_counter()
    try:
        for update in range(1, n_updates + 1):
            losses, total = _one_update(
                explainer, optimizer, groups, datasets, batch_size, rng, (lambda1, lambda2), max_grad_norm, update
            )
            for k, value in losses.items():
                history.train[k].append(value.item())
            if verbose >= 1 and update == min(_TIMED_UPDATES, n_updates) < n_updates:
                _print_estimate(time.perf_counter() - start, update, n_updates, min_delta if patience else None)
            if logger is not None and (update % log_interval == 0 or update == n_updates):
                recent = {k: float(np.mean(curve[-log_interval:])) for k, curve in history.train.items()}
                _log_losses(logger, "repr/loss", recent, update)
            if eval_data and (update % eval_interval == 0 or update == n_updates):
                val = {k: prediction_error(explainer, eval_data[k], zs[k], lambda1, lambda2, seed=seed) for k in datasets}
                explainer.train()
                if _validated(history, stop, val, update, n_updates, logger, verbose, eval_interval):
                    break
            _show(bar, update, total, history)
    finally:
        if bar is not None:
            bar.close()
        explainer.eval()
    history.seconds = time.perf_counter() - start
    return history


def _validated(
    history: ExplainerHistory,
    stop: _EarlyStop,
    val: dict[str, float],
    update: int,
    n_updates: int,
    logger: Logger | None,
    verbose: int,
    eval_interval: int,
) -> bool:
    """Record a validation measurement; True when training stops early on it."""
    history.validation.append((update, val))
    if logger is not None:
        _log_losses(logger, "repr/val_loss", val, update)
    if not (stop.converged(sum(val.values())) and update < n_updates):
        return False
    history.stopped_early = True
    if verbose >= 1:
        window = stop.patience * eval_interval
        print(
            f"Phase 1: validation loss converged (no {stop.min_delta:.0%} improvement in {window} updates): "
            f"stopped after {update} of {n_updates} updates"
        )
    return True


def _layout_groups(
    datasets: Mapping[str, TransitionData], zs: Mapping[str, np.ndarray], device: th.device
) -> list[tuple[EntityLayout, list[str], th.Tensor]]:
    """``(layout, source ids, their z [T, m])`` per layout: sources of one layout (e.g. the Navigation goals)
    go through the model in one pass."""
    by_layout: dict[EntityLayout, list[str]] = {}
    for k, data in datasets.items():
        by_layout.setdefault(data.layout, []).append(k)
    return [(lay, ks, th.as_tensor(np.stack([zs[k] for k in ks]), device=device).float()) for lay, ks in by_layout.items()]


def _show(bar: Any, update: int, total: th.Tensor, history: ExplainerHistory) -> None:
    if bar is None:
        return
    bar.update(1)
    if update % 10 == 0:
        last_val = f", val {sum(history.validation[-1][1].values()):.4g}" if history.validation else ""
        bar.set_postfix_str(f"loss {total.item():.4g}{last_val}")


def _one_update(
    explainer: RepresentationExplainer,
    optimizer: th.optim.Optimizer,
    groups: list[tuple[EntityLayout, list[str], th.Tensor]],
    datasets: Mapping[str, TransitionData],
    batch_size: int,
    rng: np.random.Generator,
    lambdas: tuple[float, float],
    max_grad_norm: float,
    update: int,
) -> tuple[dict[str, th.Tensor], th.Tensor]:
    """One explainer update: a batch of every source, the sum of their losses J_i; each source's loss and the sum."""
    device = explainer.own_state_flag.device
    losses = {}
    for layout, names, z in groups:
        batch = stack_batches([datasets[k].sample(batch_size, rng, device) for k in names])
        per_task = explainer.loss(batch, z, *lambdas, reduce=False, layout=layout).mean(-1)
        losses.update(zip(names, per_task, strict=True))
    total = th.stack(list(losses.values())).sum()
    if not bool(th.isfinite(total)):
        bad = {k: float(v) for k, v in losses.items() if not th.isfinite(v)}
        check_finite_loss(float(total.detach()), "the representation explainer's loss", f"at phase-1 update {update} ({bad})")
    optimizer.zero_grad()
    total.backward()
    th.nn.utils.clip_grad_norm_(explainer.parameters(), max_grad_norm)
    optimizer.step()
    return losses, total


class _EarlyStop:
    """Counts validation losses in a row that miss a ``min_delta`` relative gain on the best one."""

    def __init__(self, patience: int | None, min_delta: float) -> None:
        self.patience, self.min_delta = patience, min_delta
        self.best: float | None = None
        self.waited = 0

    def converged(self, loss: float) -> bool:
        if self.best is None or loss < self.best * (1.0 - self.min_delta):
            self.best, self.waited = loss, 0
        else:
            self.waited += 1
        return self.patience is not None and self.waited >= self.patience


def _log_losses(logger: Logger, key: str, losses: Mapping[str, float], update: int) -> None:
    """``key`` (the sum over sources) and ``key_<source id>`` at phase-1 update ``update``."""
    logger.record(key, sum(losses.values()))
    for k, value in losses.items():
        logger.record(f"{key}_{k}", value)
    if key == "repr/loss":
        logger.record("repr/updates", update)
    logger.dump(step=update)


def _print_estimate(elapsed: float, update: int, n_updates: int, min_delta: float | None) -> None:
    per_update = elapsed / update
    rest = _duration(per_update * (n_updates - update))
    early = f" (fewer once the validation loss stops improving by {min_delta:.0%})" if min_delta is not None else ""
    print(f"Phase 1: {per_update:.2f} s per explainer update: at most {rest} more for {n_updates - update} updates{early}")


def _check_training_inputs(
    explainer: RepresentationExplainer,
    datasets: Mapping[str, TransitionData],
    zs: Mapping[str, np.ndarray],
    n_updates: int,
    batch_size: int,
    lr: float,
    max_grad_norm: float,
    eval_data: Mapping[str, TransitionData] | None,
    eval_interval: int,
    patience: int | None,
) -> None:
    _check_sources(explainer, datasets, zs)
    check_int(n_updates, "n_updates", low=0, what="explainer training steps")
    check_int(batch_size, "batch_size", low=1, what="transitions per task per step")
    check_int(eval_interval, "eval_interval", low=1, what="updates between two validation losses")
    check_number(lr, "lr", low=0.0, low_open=True)
    check_number(max_grad_norm, "max_grad_norm", low=0.0, low_open=True, allow_inf=True)
    if patience is not None:
        check_int(patience, "patience", low=1, what="evaluations without improvement before stopping; None: no early stop")
        if not eval_data:
            raise ValueError("early stopping (patience) needs validation data: pass eval_data")
    if eval_data:
        missing = set(datasets) - set(eval_data)
        if missing:
            raise KeyError(f"eval_data has no validation transitions for {sorted(missing)}")


# updates timed before the estimate of the rest is printed
_TIMED_UPDATES = 10


def _duration(seconds: float) -> str:
    """``95`` -> ``'1.6 min'``; ``20`` -> ``'20 s'``."""
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


def stack_batches(batches: list[TensorDict]) -> TensorDict:
    """Stack per-task batches of one layout along a new leading task dimension."""
    return {k: th.stack([b[k] for b in batches]) for k in batches[0]}


def _check_sources(
    explainer: RepresentationExplainer, datasets: Mapping[str, TransitionData], zs: Mapping[str, np.ndarray]
) -> None:
    if not datasets:
        raise ValueError("need at least one source task's data")
    for k, data in datasets.items():
        if not isinstance(data, TransitionData):
            raise TypeError(f"datasets[{k!r}] must be a TransitionData, got {type(data).__name__}")
        if k not in zs:
            raise KeyError(f"no task representation for source {k!r} (representations given for {sorted(zs)})")
        if np.shape(zs[k]) != (explainer.task_rep_dim,):
            raise ValueError(f"zs[{k!r}] has shape {np.shape(zs[k])}, expected ({explainer.task_rep_dim},)")
        explainer.check_layout(data.layout, name=f"source task {k!r}")


# -- phase 1 of a model: collect, hold out, train -------------------------------------------------
# source samples kept to report the forward model's per-source error at transfer (Figure 3a)
SOURCE_ERROR_SAMPLES = 4096
# the early stop: the held-out loss every EVAL_INTERVAL updates; an improvement is MIN_DELTA of the best
EVAL_INTERVAL = 100
MIN_DELTA = 0.01


@dataclasses.dataclass
class Phase1Source:
    """One source task as phase 1 sees it.

    :param task_id: the source's id.
    :param vec_env: the VecEnv the training data is collected from (left mid-episode).
    :param z: the source's fixed representation.
    :param held_out_env: makes a fresh VecEnv of the task for the held-out steps (seed -> VecEnv),
        so the training VecEnv's episodes are those it would have without validation; None: held-out
        steps come from ``vec_env`` too.
    """

    task_id: str
    vec_env: VecEnv
    z: np.ndarray
    held_out_env: Callable[[int | None], VecEnv] | None = None


@dataclasses.dataclass
class Phase1Result:
    """What phase 1 leaves behind.

    :param final_loss: source id -> the explainer's training loss at its last update.
    :param record: ``updates``, ``stopped_early``, ``collect_seconds``, ``train_seconds`` and the
        ``validation`` losses as ``[update, {source id: loss}]``.
    :param source_samples: source id -> a subset of its data, for the per-source errors at transfer.
    """

    final_loss: dict[str, float]
    record: dict[str, Any]
    source_samples: dict[str, TransitionData]


def held_out_steps(steps: int) -> int:
    """Held-out random-policy steps per source for phase 1's validation loss: a tenth, 256 to 4096."""
    return int(min(4096, max(256, steps // 10)))


def run_phase1(
    explainer: RepresentationExplainer,
    sources: Sequence[Phase1Source],
    settings: Mapping[str, Any],
    seed: int | None,
    logger: Logger | None = None,
    progress_bar: bool = False,
    verbose: int = 0,
) -> Phase1Result:
    """Collect ``settings["steps"]`` random-policy steps per source (plus held-out ones), then train the
    explainer on them (:func:`train_explainer`); the sources' z stay fixed.

    :param explainer: the explainer, trained in place.
    :param sources: the source tasks.
    :param settings: :class:`~sb3_mattar.mattar.hyperparameters.Phase1Config` fields as a dict.
    :param seed: seed of collection (source k: ``seed + 7919 + k``; its held-out steps ``+ 104729``) and training.
    :param logger: SB3 logger for the ``repr/*`` figures.
    :param progress_bar: show progress bars (collection, explainer updates).
    :param verbose: 1 prints a line per stage.
    """
    n_val = held_out_steps(settings["steps"])
    start = time.perf_counter()
    datasets: dict[str, TransitionData] = {}
    validation: dict[str, TransitionData] = {}
    for k, source in enumerate(sources):
        source_seed = None if seed is None else seed + 7919 + k
        datasets[source.task_id] = collect_random_transitions(
            source.vec_env, settings["steps"], seed=source_seed, progress_bar=progress_bar, task_id=source.task_id
        )
        val_seed = None if source_seed is None else source_seed + 104729
        validation[source.task_id] = _held_out(source, n_val, val_seed)
    collect_s = time.perf_counter() - start
    if verbose >= 1:
        print(f"Phase 1: collected {len(datasets)} x {settings['steps']} steps in {collect_s:.0f} s")
    history = train_explainer(
        explainer,
        datasets,
        {source.task_id: source.z for source in sources},
        n_updates=settings["updates"],
        batch_size=settings["batch_size"],
        lr=settings["learning_rate"],
        lambda1=settings["lambda1"],
        lambda2=settings["lambda2"],
        logger=logger,
        progress_bar=progress_bar,
        seed=seed,
        eval_data=validation,
        eval_interval=EVAL_INTERVAL,
        patience=settings["patience"],
        min_delta=MIN_DELTA,
        verbose=verbose,
    )
    final = {task_id: float(curve[-1]) for task_id, curve in history.items() if curve}
    if verbose >= 1:
        _report(history, final)
    record = {
        "updates": history.n_updates,
        "stopped_early": history.stopped_early,
        "collect_seconds": collect_s,
        "train_seconds": history.seconds,
        "validation": [[update, losses] for update, losses in history.validation],
    }
    samples = {task_id: data.subset(SOURCE_ERROR_SAMPLES, seed) for task_id, data in datasets.items()}
    return Phase1Result(final, record, samples)


def _held_out(source: Phase1Source, n_steps: int, seed: int | None) -> TransitionData:
    if source.held_out_env is None:
        return collect_random_transitions(source.vec_env, n_steps, seed=seed, task_id=source.task_id)
    vec_env = source.held_out_env(seed)
    try:
        return collect_random_transitions(vec_env, n_steps, seed=seed, task_id=source.task_id)
    finally:
        vec_env.close()


def _report(history: ExplainerHistory, final: dict[str, float]) -> None:
    how = "stopped early: validation loss converged" if history.stopped_early else "the full budget"
    print(f"Phase 1: {history.n_updates} explainer updates in {history.seconds:.0f} s ({how})")
    last = history.validation[-1][1] if history.validation else {}
    for task_id, loss in final.items():
        held_out = f", held out {last[task_id]:.4f}" if task_id in last else ""
        print(f"Phase 1: forward-model loss on {task_id}: {loss:.4f}{held_out}")
