"""The paper's Figure 4 analogue: the fine-tuning curves of several targets, one panel each, in one PNG.

    python benchmarks/finetune_figure.py docs/results/spread_finetune_6 docs/results/spread_finetune_8 \
        docs/results/gather_finetune_15 docs/results/gather_finetune_10 --out docs/results/finetune_figure4.png

Each folder is one ``benchmark finetune`` grid (``runs/*/result.json``) or the committed copies of its
results (``*_result.json``); ``GRID_A+GRID_B`` draws the grids of one target in one panel (e.g. fine-tuning
with two ``--finetune-eps``, each fine-tuning curve labelled with where its exploration started; a run both
grids hold is drawn once). A panel draws MATTAR fine-tuning and learning from scratch with and without z
(mean over seeds, shaded between the worst and best seed); ``--metric return`` draws mean returns and
``--titles`` names the panels (default: each grid's target). It also
prints, per target, each variant's mean success at the first and the last curve point, and the seeds behind it.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
from typing import Any

import numpy as np

from sb3_mattar.benchmark.plots import aligned_curves, plot_panels
from sb3_mattar.benchmark.profiles import FINETUNE_VARIANTS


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


def panel(folders: str) -> tuple[str, dict[str, list[dict[str, Any]]], str]:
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


def summary(panels: list[tuple[str, dict[str, list[dict[str, Any]]], str]], metric: str) -> list[str]:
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", help="fine-tuning grid folders, one panel each, in this order")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--metric", choices=("success", "return"), default="success")
    parser.add_argument("--titles", nargs="+", help="one title per folder (default: each grid's target)")
    args = parser.parse_args(argv)
    if args.titles and len(args.titles) != len(args.folders):
        parser.error(f"--titles gives {len(args.titles)} titles for {len(args.folders)} folders")
    try:
        panels = [panel(folder) for folder in args.folders]
    except ValueError as error:
        parser.error(str(error))
    if args.titles:
        panels = [(title, curves, target) for title, (_, curves, target) in zip(args.titles, panels, strict=True)]
    print("\n".join(summary(panels, args.metric)))
    if plot_panels(panels, args.out, args.metric) is None:
        parser.error("no curve to draw in any folder")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
