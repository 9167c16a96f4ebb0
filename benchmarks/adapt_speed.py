"""How fast (and how well) an unseen task's representation is inferred.

Trains a representation explainer on Spread 2/4/7/9 (random-policy data), then times
``collect 50_000 steps + infer`` on Spread-5 (target: <= 60 s on a 2-core CPU), and reports the
weights mu inferred for the other unseen team sizes. With ``--gather`` it does the same for the
Gather family (sources 2/4/7/9, unseen 3/5).

    python benchmarks/adapt_speed.py                 # Spread: timing + mu table
    python benchmarks/adapt_speed.py --gather        # and Gather
    python benchmarks/adapt_speed.py --quick         # small budgets, a smoke run
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch as th
from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar.common.utils import torch_threads
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.mattar.explainer import RepresentationExplainer
from sb3_mattar.mattar.phase1 import train_explainer
from sb3_mattar.mattar.task_rep import orthonormal_representations
from sb3_mattar.mattar.transfer import fit_task_weights
from sb3_mattar.mattar.transitions import collect_random_transitions

SOURCES = (2, 4, 7, 9)


def _collect(env_id: str, steps: int, seed: int, n_envs: int):
    return collect_random_transitions(make_team_vec_env(env_id, n_envs=n_envs), steps, seed=seed, task_id=env_id)


def run_family(family: str, unseen: tuple[int, ...], args: argparse.Namespace, timed: int | None) -> dict:
    """Train on the family's sources, infer every unseen size; time collection and inference for ``timed``."""
    ids = [f"mattar/{family}-{n}-v0" for n in SOURCES]
    t0 = time.perf_counter()
    data = {k: _collect(k, args.repr_steps, seed=i, n_envs=args.n_envs) for i, k in enumerate(ids)}
    collect_sources_s = time.perf_counter() - t0
    zs = dict(zip(ids, orthonormal_representations(len(ids), args.task_rep_dim, seed=args.seed), strict=True))
    th.manual_seed(args.seed)
    explainer = RepresentationExplainer(data[ids[0]].layout, task_rep_dim=args.task_rep_dim)
    t0 = time.perf_counter()
    curves = train_explainer(explainer, data, zs, n_updates=args.updates, batch_size=args.batch_size, seed=args.seed)
    train_s = time.perf_counter() - t0
    out = {
        "sources": ids,
        "collect_sources_s": collect_sources_s,
        "train_s": train_s,
        "train_updates": args.updates,
        "final_train_loss": {k: float(np.mean(v[-50:])) for k, v in curves.items()},
        "unseen": {},
    }
    for n in unseen:
        env_id = f"mattar/{family}-{n}-v0"
        t0 = time.perf_counter()
        new = _collect(env_id, args.adapt_steps, seed=100 + n, n_envs=args.n_envs)
        collect_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        rep = fit_task_weights(explainer, new, zs, n_updates=args.infer_updates, source_data=data, seed=args.seed)
        infer_s = time.perf_counter() - t0
        out["unseen"][env_id] = {
            "weights": rep.weights,
            "source_errors": rep.source_errors,
            "collect_s": collect_s,
            "infer_s": infer_s,
            "total_s": collect_s + infer_s,
        }
        mu = "  ".join(f"{k.split('-')[1]}:{v:.2f}" for k, v in rep.weights.items())
        print(f"{env_id}: mu {mu} | collect {collect_s:.1f} s, infer {infer_s:.1f} s", flush=True)
        if n == timed:
            out["timed"] = {"task": env_id, "collect_s": collect_s, "infer_s": infer_s, "total_s": collect_s + infer_s}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repr-steps", type=int, default=50_000, help="random-policy steps per source task")
    parser.add_argument("--adapt-steps", type=int, default=50_000, help="random-policy steps on the unseen task")
    parser.add_argument("--updates", type=int, default=800, help="explainer training updates")
    parser.add_argument("--infer-updates", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--task-rep-dim", type=int, default=32)
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core machine)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gather", action="store_true", help="also the Gather family")
    parser.add_argument("--quick", action="store_true", help="small budgets (smoke run)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "adapt_speed.json"))
    args = parser.parse_args()
    if args.quick:
        args.repr_steps, args.updates, args.infer_updates = 5_000, 50, 50
    with torch_threads(args.threads):
        run(args)


def run(args: argparse.Namespace) -> None:
    results = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores (shared with other jobs while measured)",
        "torch_threads": args.threads,
        "args": vars(args),
        "spread": run_family("Spread", (5, 3, 6, 8), args, timed=5),
    }
    timed = results["spread"]["timed"]
    print(
        f"Spread-5 adapt: collect {args.adapt_steps} steps {timed['collect_s']:.1f} s + infer {timed['infer_s']:.1f} s "
        f"= {timed['total_s']:.1f} s (target <= 60 s)"
    )
    if args.gather:
        results["gather"] = run_family("Gather", (3, 5), args, timed=None)
    save_json(results, args.out)


if __name__ == "__main__":
    main()
