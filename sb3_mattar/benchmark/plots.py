"""Learning-curve figures: success rate against env steps, mean over seeds, seeds shaded (min-max)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def aligned_curves(curves: Sequence[dict[str, Any]], task: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Put one task's curves from several seeds on the first seed's step grid.

    :param curves: per seed, ``{"steps": [...], "success": {task: [...]}}``.
    :param task: the task.
    :return: ``(steps [T], success [n_seeds, T])``, or None if no seed has a point.
    """
    usable = [c for c in curves if c["steps"] and task in c["success"]]
    if not usable:
        return None
    steps = np.asarray(usable[0]["steps"], dtype=np.float64)
    # Seeds may log at slightly different step counts (vectorised envs step in chunks).
    values = [np.interp(steps, np.asarray(c["steps"], dtype=np.float64), np.asarray(c["success"][task])) for c in usable]
    return steps, np.stack(values)


def plot_curves(
    curves_by_label: dict[str, Sequence[dict[str, Any]]], task: str, path: str, title: str | None = None
) -> str | None:
    """One PNG: one line per method (mean over seeds), shaded between the worst and best seed.

    :param curves_by_label: method label -> its seeds' curves.
    :param task: the task whose success is plotted.
    :param path: PNG file to write.
    :param title: figure title (default: the task's name).
    :return: ``path``, or None when there was nothing to plot (no file written).
    """
    fig, ax = plt.subplots(figsize=(5, 3.5))
    drawn = False
    for label, curves in curves_by_label.items():
        aligned = aligned_curves(curves, task)
        if aligned is None:
            continue
        steps, values = aligned
        (line,) = ax.plot(steps, values.mean(axis=0), label=f"{label} ({len(values)} seed{'s' * (len(values) > 1)})")
        ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.2)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set(xlabel="env steps", ylabel="success rate", ylim=(-0.02, 1.02), title=title or task.split("/")[-1])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
