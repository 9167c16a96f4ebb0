"""Transfer (paper Section 2.1): an unseen task's representation as a convex combination of the sources'."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th

from sb3_mattar.common.progress import progress
from sb3_mattar.common.validation import (
    check_finite_loss,
    check_int,
    check_number,
)
from sb3_mattar.mattar.explainer import RepresentationExplainer, prediction_error
from sb3_mattar.mattar.losses import transfer_objective
from sb3_mattar.mattar.task_rep import TaskRepresentation
from sb3_mattar.mattar.transitions import TransitionData


def fit_task_weights(
    explainer: RepresentationExplainer,
    data: TransitionData,
    source_zs: Mapping[str, np.ndarray],
    n_updates: int = 300,
    lr: float = 0.05,
    lambda_h: float = 0.1,
    lambda1: float = 1.0,
    lambda2: float = 10.0,
    lambda_loc: float = 1.0,
    source_data: Mapping[str, TransitionData] | None = None,
    task_id: str | None = None,
    progress_bar: bool = False,
    seed: int | None = None,
    batch_size: int = 512,
    eval_size: int = 4096,
) -> TaskRepresentation:
    """Fit an unseen task's z as a convex combination of the source representations (paper Section 2.1).

    theta is frozen; ``mu = softmax(w)`` with ``w`` initialised equal (zeros, so mu starts
    uniform); ``z = sum_i mu_i z_i``; Adam minimises, on ``data``,

        ``J(z(mu)) + lambda_h * H(mu) + lambda_loc * sum_i mu_i J(z_i)``

    with ``H(mu) = -sum_i mu_i log mu_i`` the Shannon entropy and ``J(z_i)`` the prediction loss
    of source i's own forward model on the new data (computed once: theta is frozen).

    Sign of the entropy term: the paper adds ``lambda H(mu)`` "to make the learning more stable"
    without saying whether it is minimised or maximised. We *minimise* it (``+lambda_h * H``),
    which pushes mu towards few sources; use a negative ``lambda_h`` to spread mu instead.
    The uniform start is a stationary point of H, so the prediction loss breaks the tie.

    Locality term (``lambda_loc``, not in the paper; ``lambda_loc=0`` is the paper's objective):
    the explainer is affine in z, so ``z(mu)`` generates a blend of the sources' forward models, and a
    blend of distant sources can fit the new data as well as the nearest ones. The term charges each
    source's weight with that source's own loss on the new data, so a mixture is made of sources that
    each explain the data. It is linear in mu (it prefers the best single source); the blend's loss grades
    the weights between the good sources. Both terms are prediction losses on the same data, so
    ``lambda_loc`` has no units and keeps its meaning across task families. Its effect on mu is measured
    in docs/results.md (Table 6 and the case study).

    :param explainer: the trained explainer (left unchanged).
    :param data: random-policy transitions of the new task.
    :param source_zs: source id -> z_i.
    :param n_updates: Adam steps on w.
    :param lr: Adam learning rate of w.
    :param lambda_h: weight of the entropy term.
    :param lambda1: weight of the observation error.
    :param lambda2: weight of the reward error.
    :param lambda_loc: weight of the locality term ``sum_i mu_i J(z_i)``; 0 gives the paper's objective.
    :param source_data: source id -> transitions; if given, ``source_errors`` holds the
        forward-model loss (without the entropy term) on each source's data driven by the new z.
    :param task_id: id of the new task (default: ``data.task_id``).
    :param progress_bar: show a progress bar.
    :param seed: seeds the minibatch sampling.
    :param batch_size: transitions per step.
    :param eval_size: transitions (at most) used to measure each source error and each source's own fit.
    :return: the inferred :class:`TaskRepresentation`.
    """
    _check_inputs(data, source_zs, n_updates, batch_size, eval_size, lr, (lambda_h, lambda1, lambda2, lambda_loc))
    task_id = task_id or data.task_id
    explainer.check_layout(data.layout, name=f"task {task_id!r}")
    names = list(source_zs)
    z_src = th.as_tensor(
        np.stack([np.asarray(source_zs[k], np.float32) for k in names]), device=explainer.own_state_flag.device
    )
    if z_src.shape[1] != explainer.task_rep_dim:
        raise ValueError(f"source representations have dimension {z_src.shape[1]}, expected {explainer.task_rep_dim}")
    requires_grad = [p.requires_grad for p in explainer.parameters()]
    explainer.requires_grad_(False)  # freeze theta
    explainer.eval()
    bar = progress(n_updates, progress_bar, "transfer: inferring mu")
    try:
        own_fit = _own_fits(explainer, data, z_src, lambda1, lambda2, eval_size, seed) if lambda_loc else None
        weights = {"lambda_h": lambda_h, "lambda_loc": lambda_loc, "lambda1": lambda1, "lambda2": lambda2}
        w, curve = _fit_mu(explainer, data, z_src, own_fit, weights, n_updates, lr, batch_size, seed, task_id, bar, names)
    finally:
        for p, flag in zip(explainer.parameters(), requires_grad, strict=True):
            p.requires_grad_(flag)
        if bar is not None:
            bar.close()
    with th.no_grad():
        mu = th.softmax(w, dim=0)
        z = mu @ z_src
    errors = {}
    if source_data is not None:
        errors = {k: prediction_error(explainer, d, z, lambda1, lambda2, eval_size, seed) for k, d in source_data.items()}
    return TaskRepresentation(
        task_id=task_id,
        weights={k: float(m) for k, m in zip(names, mu.tolist(), strict=True)},
        z=z.cpu().numpy().astype(np.float32),
        loss_curve=curve,
        source_errors=errors,
    )


def _fit_mu(
    explainer: RepresentationExplainer,
    data: TransitionData,
    z_src: th.Tensor,
    own_fit: th.Tensor | None,
    weights: dict[str, float],
    n_updates: int,
    lr: float,
    batch_size: int,
    seed: int | None,
    task_id: str,
    bar: Any,
    names: list[str],
) -> tuple[th.Tensor, list[float]]:
    """Adam on mu's logits w (from zeros: a uniform mu); the logits and the objective at every step."""
    rng = np.random.default_rng(seed)
    w = th.zeros(len(z_src), device=z_src.device, requires_grad=True)
    optimizer = th.optim.Adam([w], lr=lr)
    own_fit = th.zeros_like(w) if own_fit is None else own_fit
    curve: list[float] = []
    for _ in range(n_updates):
        mu = th.softmax(w, dim=0)
        batch = data.sample(batch_size, rng, z_src.device)
        loss = explainer.loss(batch, mu @ z_src, weights["lambda1"], weights["lambda2"], layout=data.layout)
        objective, entropy = transfer_objective(loss, mu, own_fit, weights["lambda_h"], weights["lambda_loc"])
        value = objective.item()
        check_finite_loss(
            value,
            "the task-representation objective",
            f"at inference step {len(curve) + 1} of task {task_id!r} (prediction loss {loss.item()}, entropy "
            f"{entropy.item()}, lambda_h {weights['lambda_h']}, lambda_loc {weights['lambda_loc']}); mu was not updated",
        )
        optimizer.zero_grad()
        objective.backward()
        optimizer.step()
        curve.append(value)
        if bar is not None:
            bar.update(1)
            if len(curve) % 10 == 0:
                top = int(mu.argmax())
                bar.set_postfix_str(f"objective {curve[-1]:.4g}, largest mu {mu[top].item():.2f} on {names[top]}")
    return w, curve


def _check_inputs(
    data: Any,
    source_zs: Mapping[str, np.ndarray],
    n_updates: int,
    batch_size: int,
    eval_size: int,
    lr: float,
    lambdas: tuple[float, float, float, float],
) -> None:
    if not isinstance(data, TransitionData):
        raise TypeError(f"data must be a TransitionData, got {type(data).__name__}")
    if not source_zs:
        raise ValueError("need at least one source task representation")
    check_int(n_updates, "n_updates", low=1, what="optimisation steps on mu")
    check_int(batch_size, "batch_size", low=1)
    check_int(eval_size, "eval_size", low=1)
    check_number(lr, "lr", low=0.0, low_open=True)
    for name, value in zip(("lambda_h", "lambda1", "lambda2", "lambda_loc"), lambdas, strict=True):
        check_number(value, name)


def _own_fits(
    explainer: RepresentationExplainer,
    data: TransitionData,
    z_src: th.Tensor,
    lambda1: float,
    lambda2: float,
    eval_size: int,
    seed: int | None,
) -> th.Tensor:
    """``J(z_i)`` of every source i on ``data``, on the fixed subset :func:`prediction_error` draws."""
    fits = [prediction_error(explainer, data, z_i, lambda1, lambda2, eval_size, seed) for z_i in z_src]
    return th.tensor(fits, dtype=th.float32, device=z_src.device)
