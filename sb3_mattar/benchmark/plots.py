"""Learning-curve figures: success rate (or return) against env steps, mean over seeds, seeds shaded (min-max).

Also the paper's Figure 4 analogue (``python -m sb3_mattar.benchmark figure``): the fine-tuning curves of several
targets, one panel per fine-tuning grid (``GRID_A+GRID_B`` joins the grids of one target in one panel).
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from sb3_mattar.benchmark.profiles import FINETUNE_VARIANTS  # noqa: E402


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


def _seeds(n: int) -> str:
    return f"{n} seed{'s' * (n > 1)}"


def draw_curves(
    ax: Any,
    curves_by_label: dict[str, Sequence[dict[str, Any]]],
    task: str,
    metric: str = "success",
    seeds_in_label: bool = True,
) -> list[int]:
    """Draw one line per method (mean over seeds), shaded between the worst and best seed, on ``ax``.

    :param ax: a matplotlib axes.
    :param curves_by_label: method label -> its seeds' curves.
    :param task: the task whose curve is drawn.
    :param metric: ``"success"`` (success rate) or ``"return"`` (mean return).
    :param seeds_in_label: name each line's number of seeds in its legend label.
    :return: the number of seeds of each line drawn (empty: nothing drawn).
    """
    counts = []
    for label, curves in curves_by_label.items():
        aligned = aligned_curves(curves, task, metric)
        if aligned is None:
            continue
        steps, values = aligned
        (line,) = ax.plot(steps, values.mean(axis=0), label=f"{label} ({_seeds(len(values))})" if seeds_in_label else label)
        ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.2)
        counts.append(len(values))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1e3:g}k" if x else "0"))
    ax.set(xlabel="env steps", ylabel="success rate" if metric == "success" else "mean return")
    if metric == "success":
        ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    return counts


def _save(fig: Any, path: str, rect: tuple[float, float, float, float] = (0, 0, 1, 1)) -> str:
    fig.tight_layout(rect=rect)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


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
    if not draw_curves(ax, curves_by_label, task, metric):
        plt.close(fig)
        return None
    ax.set_title(title or task.split("/")[-1])
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_panels(
    panels: Sequence[tuple[str, dict[str, Sequence[dict[str, Any]]], str]], path: str, metric: str = "success"
) -> str | None:
    """One PNG with a panel per ``(title, curves_by_label, task)``, side by side, one legend for all.

    :param panels: per panel its title, its method label -> seeds' curves, and its task.
    :param path: PNG file to write.
    :param metric: ``"success"`` or ``"return"``.
    :return: ``path``, or None when no panel had anything to plot (no file written).
    """
    if not panels:
        return None
    wide = len(panels) >= 3
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4 if wide else 4.0), squeeze=False)
    legend: dict[str, Any] = {}
    for ax, (title, curves_by_label, task) in zip(axes[0], panels, strict=True):
        counts = draw_curves(ax, curves_by_label, task, metric, seeds_in_label=False)
        seeds = _seeds(counts[0]) if len(set(counts)) == 1 else "seeds " + " / ".join(map(str, counts))
        ax.set_title(f"{title} ({seeds})" if counts else f"{title} (no run yet)", fontsize=10)
        legend.update(zip(*reversed(ax.get_legend_handles_labels()), strict=True))
    if not legend:
        plt.close(fig)
        return None
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=3 if wide else 1, fontsize=8)
    return _save(fig, path, rect=(0, 0.1 if wide else 0.2, 1, 1))  # room below the panels for the legend


# -- the fine-tuning figure (Figure 4) -------------------------------------------------------------------
def finished_runs(folder: str) -> list[dict[str, Any]]:
    """A fine-tuning grid folder's finished results, or the committed copies of them."""
    paths = sorted(glob.glob(os.path.join(folder, "runs", "*", "result.json")))
    paths = paths or sorted(glob.glob(os.path.join(folder, "*_result.json")))
    runs = []
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        if result.get("complete") and result["spec"]["method"] in FINETUNE_VARIANTS:
            runs.append(result)
    return runs


def _exploration(eps: float | None) -> str:
    return "initial epsilon" if eps is None else f"epsilon {eps:g}"


def finetune_panel(folders: str) -> tuple[str, dict[str, list[dict[str, Any]]], str]:
    """``(title, variant label -> seeds' curves, target)`` of one grid, or of the ``+``-joined grids of one target.

    :raises ValueError: if a folder holds no finished fine-tuning run, or the grids have different targets.
    """
    runs: dict[tuple[str, int, float | None], dict[str, Any]] = {}
    targets = set()
    for folder in folders.split("+"):
        found = finished_runs(folder)
        if not found:
            raise ValueError(f"{folder!r} holds no finished fine-tuning run (runs/*/result.json or *_result.json)")
        for run in found:
            spec = run["spec"]
            runs.setdefault((spec["method"], spec["seed"], spec.get("finetune_eps")), run)
            targets.add(spec["unseen"][0])
    if len(targets) > 1:
        raise ValueError(f"{folders!r} joins grids of different targets: {sorted(targets)}")
    target = targets.pop()
    start_eps = sorted({eps for method, _, eps in runs if method == "finetune"}, key=lambda e: -1.0 if e is None else e)
    lines = [(key, eps) for key in FINETUNE_VARIANTS for eps in (start_eps if key == "finetune" else [None])]
    # the first fine-tuning curve keeps its place (and colour) as in a one-grid panel; the others come last
    lines = lines[:1] + lines[len(start_eps) :] + lines[1 : len(start_eps)]
    curves: dict[str, list[dict[str, Any]]] = {}
    for key, eps in lines:
        found = [r["figures"]["curve"] for (m, _, e), r in runs.items() if m == key and (key != "finetune" or e == eps)]
        if found:
            label = FINETUNE_VARIANTS[key]
            curves[f"{label} ({_exploration(eps)})" if key == "finetune" and len(start_eps) > 1 else label] = found
    return target.split("/")[-1].removesuffix("-v0"), curves, target


def figure_summary(panels: list[tuple[str, dict[str, list[dict[str, Any]]], str]], metric: str) -> list[str]:
    """One line per panel and variant: seeds, the seed-mean at the first and last curve point, and its maximum."""
    lines = []
    for title, curves, target in panels:
        for label, seeds in curves.items():
            aligned = aligned_curves(seeds, target, metric)
            if aligned is None:
                continue
            steps, values = aligned
            mean = values.mean(axis=0)
            lines.append(
                f"{title:>12} | {label:<30} | {len(values)} seed(s) | @{int(steps[0]):>6}: {mean[0]:.2f}"
                f" | @{int(steps[-1]):>6}: {mean[-1]:.2f} | max {np.max(mean):.2f}"
            )
    return lines


def finetune_figure(folders: Sequence[str], out: str, metric: str = "success", titles: Sequence[str] | None = None) -> str:
    """Draw one panel per fine-tuning grid (``+``-joined grids share a panel) into ``out`` and print the summary.

    :param folders: fine-tuning grid folders (``runs/*/result.json``) or their committed copies (``*_result.json``).
    :param out: PNG file to write.
    :param metric: ``"success"`` or ``"return"``.
    :param titles: one title per folder (default: each grid's target).
    :return: ``out``.
    :raises ValueError: for a folder without finished runs, a title count that does not match, or nothing to draw.
    """
    if titles and len(titles) != len(folders):
        raise ValueError(f"--titles gives {len(titles)} titles for {len(folders)} folders")
    panels = [finetune_panel(folder) for folder in folders]
    if titles:
        panels = [(title, curves, target) for title, (_, curves, target) in zip(titles, panels, strict=True)]
    print("\n".join(figure_summary(panels, metric)))
    if plot_panels(panels, out, metric) is None:
        raise ValueError("no curve to draw in any folder")
    print(f"wrote {out}")
    return out
