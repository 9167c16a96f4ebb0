"""Why mu picks the sources it picks: the forward model's error split into its terms, per source z_i, per unseen task.

mu depends on phase 1 only (the explainer), not on the policy, so this trains MATTAR's explainer on the
family's sources at the library's phase-1 defaults (``--steps`` random-policy steps per source, 700
updates) and then, on each unseen task's random-policy data, reports for every source z_i

- ``J(z_i)`` split into ``e_s`` (next state), ``e_o`` (next observations, times lambda1) and ``e_r`` (reward,
  times lambda2), the terms of the transfer objective;
- mu under the paper's objective (``lambda_loc=0``) and with the locality term (``lambda_loc=1``, the
  default), both at the authors' entropy weight ``lambda_h=0.1`` (the paper's Table 6 layout).

    python benchmarks/mu_diagnosis.py --family spread                 # Spread 2/4/7/9 -> 3/5/6/8
    python benchmarks/mu_diagnosis.py --family gather --seed 1
    python benchmarks/mu_diagnosis.py --family spread --steps 5000 --updates 100   # a smoke run

Writes ``benchmarks/results/mu_diagnosis/<family>-seed<k>.json``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch as th
from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar import MATTAR
from sb3_mattar.benchmark.profiles import get_family
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.mattar.transfer import infer_task_representation
from sb3_mattar.mattar.transitions import TransitionData, collect_random_transitions

HERE = os.path.dirname(os.path.abspath(__file__))
SAMPLES = 4096  # transitions per unseen task for the error terms (a fixed random subset)


@th.no_grad()
def error_terms(model: MATTAR, data: TransitionData, z: np.ndarray, seed: int) -> dict[str, float]:
    """``J(z)`` on ``data`` and its three terms; J is linear in the weights, so each term is one call."""
    p = model.phase1_kwargs
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(data), size=min(SAMPLES, len(data)), replace=False)
    batch = data.batch(idx, model.explainer.own_state_flag.device)

    def loss(lambda1: float, lambda2: float) -> float:
        return float(model.explainer.loss(batch, z, lambda1, lambda2, layout=data.layout))

    e_s = loss(0.0, 0.0)
    e_o = loss(p["lambda1"], 0.0) - e_s
    e_r = loss(0.0, p["lambda2"]) - e_s
    return {"J": e_s + e_o + e_r, "e_s": e_s, "e_o": e_o, "e_r": e_r}


def mu_under(model: MATTAR, data: TransitionData, zs: dict[str, np.ndarray], lambda_loc: float, seed: int) -> dict:
    p, t = model.phase1_kwargs, model.transfer_kwargs
    rep = infer_task_representation(
        model.explainer,
        data,
        zs,
        n_updates=t["updates"],
        lr=t["learning_rate"],
        lambda_h=0.1,
        lambda1=p["lambda1"],
        lambda2=p["lambda2"],
        lambda_loc=lambda_loc,
        seed=seed,
    )
    return {"weights": rep.weights, "J_of_mu_z": error_terms(model, data, rep.z, seed)}


def diagnose(model: MATTAR, unseen: list[str], steps: int, seed: int) -> dict:
    zs = {task_id: info.z for task_id, info in model.task_registry.items() if info.is_source}
    out = {}
    for task in unseen:
        data = collect_random_transitions(make_team_vec_env(task, n_envs=8, seed=seed), steps, seed=seed, task_id=task)
        out[task] = {
            "reward_rate": float((data.reward != 0).mean()),
            "per_source": {k: error_terms(model, data, z, seed) for k, z in zs.items()},
            "mu_lambda_loc_0": mu_under(model, data, zs, 0.0, seed),
            "mu_lambda_loc_1": mu_under(model, data, zs, 1.0, seed),
        }
        print_task(task, out[task])
    return out


def print_task(task: str, row: dict) -> None:
    print(f"\n{task} (random-policy reward rate {row['reward_rate']})")
    print(f"{'source':24s} {'J':>9s} {'e_s':>9s} {'e_o':>9s} {'e_r':>9s}  mu(loc 0)  mu(loc 1)")
    for k, e in row["per_source"].items():
        m0, m1 = row["mu_lambda_loc_0"]["weights"][k], row["mu_lambda_loc_1"]["weights"][k]
        print(f"{k:24s} {e['J']:9.5f} {e['e_s']:9.5f} {e['e_o']:9.5f} {e['e_r']:9.5f}  {m0:9.2f}  {m1:9.2f}")
    for key in ("mu_lambda_loc_0", "mu_lambda_loc_1"):
        e = row[key]["J_of_mu_z"]
        print(f"{'J(z(mu)), ' + key[3:]:24s} {e['J']:9.5f} {e['e_s']:9.5f} {e['e_o']:9.5f} {e['e_r']:9.5f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--family", default="spread")
    parser.add_argument("--steps", type=int, default=50_000, help="random-policy steps per source and per unseen task")
    parser.add_argument("--updates", type=int, default=None, help="explainer updates (default: the library's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    family = get_family(args.family)
    sources = [family.env_id(s) for s in family.sources]
    unseen = [family.env_id(u) for u in family.unseen]
    phase1 = {"steps": args.steps} | ({"updates": args.updates} if args.updates else {})
    model = MATTAR("PINPolicy", sources, seed=args.seed, n_threads=args.threads, phase1_kwargs=phase1)
    start = time.perf_counter()
    model.learn_task_representations()
    phase1_s = time.perf_counter() - start
    print(f"phase 1: {phase1_s:.0f} s, final loss {model.repr_loss}")
    rows = diagnose(model, unseen, args.steps, args.seed)
    out = args.out or os.path.join(HERE, "results", "mu_diagnosis", f"{family.name}-seed{args.seed}.json")
    payload = {
        "args": vars(args),
        "phase1_kwargs": model.phase1_kwargs,
        "phase1_s": round(phase1_s, 1),
        "final_loss": model.repr_loss,
        "tasks": rows,
        "total_s": round(time.perf_counter() - start, 1),
    }
    save_json(payload, out)


if __name__ == "__main__":
    main()
