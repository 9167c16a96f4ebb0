"""Learning-curve figures: success rate (or return) against env steps, mean over seeds, seeds shaded (min-max)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _points(curve: dict[str, Any], task: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """One seed's ``(steps, values)`` of ``metric``, without the points that lack a value."""
    values = curve.get(metric, {}).get(task)
    if not values:  # a curve written before returns were kept
        return np.zeros(0), np.zeros(0)
    kept = [(s, v) for s, v in zip(curve["steps"], values, strict=True) if v is not None]
    return np.asarray([s for s, _ in kept], dtype=np.float64), np.asarray([v for _, v in kept], dtype=np.float64)


def aligned_curves(
    curves: Sequence[dict[str, Any]], task: str, metric: str = "success"
) -> tuple[np.ndarray, np.ndarray] | None:
    """Put one task's curves from several seeds on the first seed's step grid.

    :param curves: per seed, ``{"steps": [...], "success": {task: [...]}, "return": {task: [...]}}``
        (a point without a value, None, is left out).
    :param task: the task.
    :param metric: ``"success"`` or ``"return"``.
    :return: ``(steps [T], values [n_seeds, T])``, or None if no seed has a point.
    """
    usable = [p for p in (_points(c, task, metric) for c in curves) if len(p[0])]
    if not usable:
        return None
    steps = usable[0][0]
    # Seeds may log at slightly different step counts (vectorised envs step in chunks).
    return steps, np.stack([np.interp(steps, s, v) for s, v in usable])


def plot_curves(
    curves_by_label: dict[str, Sequence[dict[str, Any]]],
    task: str,
    path: str,
    title: str | None = None,
    metric: str = "success",
) -> str | None:
    """One PNG: one line per method (mean over seeds), shaded between the worst and best seed.

    :param curves_by_label: method label -> its seeds' curves.
    :param task: the task whose curve is plotted.
    :param path: PNG file to write.
    :param title: figure title (default: the task's name).
    :param metric: ``"success"`` (success rate) or ``"return"`` (mean return).
    :return: ``path``, or None when there was nothing to plot (no file written).
    """
    fig, ax = plt.subplots(figsize=(5, 3.5))
    drawn = False
    for label, curves in curves_by_label.items():
        aligned = aligned_curves(curves, task, metric)
        if aligned is None:
            continue
        steps, values = aligned
        (line,) = ax.plot(steps, values.mean(axis=0), label=f"{label} ({len(values)} seed{'s' * (len(values) > 1)})")
        ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.2)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ylabel = "success rate" if metric == "success" else "mean return"
    ax.set(xlabel="env steps", ylabel=ylabel, title=title or task.split("/")[-1])
    if metric == "success":
        ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
