"""How mu depends on how long the explainer trains: Spread 2/4/7/9, mu on the unseen sizes at checkpoints.

Trains one explainer for ``--updates`` updates (256 transitions per source per update, 50k random-policy
steps per source, the held-out loss every 100 updates), keeps its weights at each checkpoint, and infers
mu on Spread 5, 3, 6 and 8 (50k steps each) with every kept explainer. A size is *matched* when mu's
largest weight is on a source nearest in team size (3: 2 or 4; 5: 4; 6: 7; 8: 7 or 9).

    python benchmarks/phase1_checkpoints.py                       # checkpoints 200 ... 2000
    python benchmarks/phase1_checkpoints.py --checkpoints 100 200 --updates 200
    python benchmarks/phase1_checkpoints.py --seed 1             # other data, z and initial weights

Writes ``benchmarks/results/phase1_checkpoints.json`` (seed 0) or ``phase1_checkpoints_seed<k>.json``.
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import torch as th
from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar.common.utils import torch_threads
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.mattar.explainer import RepresentationExplainer
from sb3_mattar.mattar.phase1 import train_explainer
from sb3_mattar.mattar.task_rep import orthonormal_representations
from sb3_mattar.mattar.transfer import infer_task_representation
from sb3_mattar.mattar.transitions import collect_random_transitions

SOURCES = (2, 4, 7, 9)
NEAREST = {3: {2, 4}, 5: {4}, 6: {7}, 8: {7, 9}}


class _Checkpoints:
    """A stand-in logger: a dump of ``train_explainer`` at a checkpoint keeps the explainer weights."""

    def __init__(self, explainer: RepresentationExplainer, at: list[int]) -> None:
        self.explainer, self.at, self.kept = explainer, set(at), {}

    def record(self, *args, **kwargs) -> None:
        pass

    def dump(self, step: int = 0) -> None:
        if step in self.at and step not in self.kept:
            self.kept[step] = copy.deepcopy(self.explainer.state_dict())


def _collect(task: str, steps: int, seed: int):
    return collect_random_transitions(make_team_vec_env(task, n_envs=8), steps, seed=seed, task_id=task)


def _mu_row(explainer: RepresentationExplainer, unseen: dict, zs: dict, held_out: dict, seed: int) -> dict:
    """mu on every unseen size with the explainer as it is now, and whether its top source is a nearest size."""
    row = {}
    for n, new in unseen.items():
        start = time.perf_counter()
        rep = infer_task_representation(explainer, new, zs, source_data=held_out, seed=seed)
        top = int(rep.top(1)[0][0].split("-")[1])
        row[str(n)] = {
            "weights": rep.weights,
            "source_errors": rep.source_errors,
            "top": top,
            "matched": top in NEAREST[n],
            "seconds": time.perf_counter() - start,
        }
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--checkpoints", nargs="+", type=int, default=[200, 300, 400, 500, 700, 1000, 1500, 2000])
    parser.add_argument("--steps", type=int, default=50_000, help="random-policy steps per source and per unseen task")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="seeds the data, the z and the explainer's initial weights")
    parser.add_argument("--out", default=None, help="JSON file (default: results/phase1_checkpoints[_seed<k>].json)")
    args = parser.parse_args()
    name = "phase1_checkpoints.json" if args.seed == 0 else f"phase1_checkpoints_seed{args.seed}.json"
    args.out = args.out or os.path.join(os.path.dirname(__file__), "results", name)
    seed = args.seed * 1000  # seed 0 keeps the data of the first measurement
    ids = [f"mattar/Spread-{n}-v0" for n in SOURCES]
    with torch_threads(args.threads):
        data = {k: _collect(k, args.steps, seed + i) for i, k in enumerate(ids)}
        held_out = {k: _collect(k, 4096, seed + 500 + i) for i, k in enumerate(ids)}
        zs = dict(zip(ids, orthonormal_representations(len(ids), 32, seed=args.seed), strict=True))
        th.manual_seed(args.seed)
        explainer = RepresentationExplainer(data[ids[0]].layout, task_rep_dim=32)
        checkpoints = _Checkpoints(explainer, args.checkpoints)
        history = train_explainer(
            explainer,
            data,
            zs,
            n_updates=args.updates,
            seed=args.seed,
            logger=checkpoints,
            eval_data=held_out,
            eval_interval=100,
        )
        unseen = {n: _collect(f"mattar/Spread-{n}-v0", args.steps, seed + 100 + n) for n in NEAREST}
        results = {"args": vars(args), "train_seconds": history.seconds, "validation": history.validation, "checkpoints": {}}
        for step, state in sorted(checkpoints.kept.items()):
            explainer.load_state_dict(state)
            row = results["checkpoints"][str(step)] = _mu_row(explainer, unseen, zs, held_out, args.seed)
            tops = ", ".join(f"{n}->{r['top']}" for n, r in row.items())
            print(f"{step:5d} updates: top source {tops}  ({sum(r['matched'] for r in row.values())}/4 matched)")
    save_json(results, args.out)


if __name__ == "__main__":
    main()
