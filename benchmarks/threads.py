"""Torch threads on a small CPU: 1 against 2 (all cores here) for the three kinds of work MATTAR does.

For each thread count, alternating in rounds so that a change of load hits every setting alike:

- ``policy``: one policy update (``MATTAR.train``, 32 episodes of ``mattar/Spread-4-v0``);
- ``explainer``: one phase-1 update (256 transitions from each of Spread 2/4/7/9);
- ``adapt``: one step of inferring mu (512 transitions of Spread-5, the explainer frozen);

first with the machine as it is (other jobs may be running: the load average is recorded), then
with one more busy process that spins on a core, as another user's job would.

    python benchmarks/threads.py               # all of it
    python benchmarks/threads.py --quick       # fewer rounds and repetitions

Writes ``benchmarks/results/threads.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

import numpy as np
from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar import MATTAR
from sb3_mattar.common.utils import torch_threads
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.mattar.explainer import RepresentationExplainer
from sb3_mattar.mattar.phase1 import train_explainer
from sb3_mattar.mattar.task_rep import orthonormal_representations
from sb3_mattar.mattar.transfer import fit_task_weights
from sb3_mattar.mattar.transitions import collect_random_transitions

SPREAD = [f"mattar/Spread-{n}-v0" for n in (2, 4, 7, 9)]


def make_work(reps: int) -> dict:
    """The three kinds of work, each a function that does ``reps`` units and returns nothing."""
    policy_model = MATTAR("PINPolicy", "mattar/Spread-4-v0", batch_size=32, use_task_rep=False, seed=0, n_threads=None)
    policy_model.learn(40 * 50)  # fill the buffer past one batch of 32 episodes
    data = {
        k: collect_random_transitions(make_team_vec_env(k, n_envs=8), 5_000, seed=i, task_id=k) for i, k in enumerate(SPREAD)
    }
    zs = dict(zip(SPREAD, orthonormal_representations(4, 32, seed=0), strict=True))
    explainer = RepresentationExplainer(data[SPREAD[0]].layout)
    unseen = collect_random_transitions(make_team_vec_env("mattar/Spread-5-v0", n_envs=8), 5_000, seed=9)
    return {
        "policy": lambda: policy_model.train(reps),
        "explainer": lambda: train_explainer(explainer, data, zs, n_updates=reps, seed=0),
        "adapt": lambda: fit_task_weights(explainer, unseen, zs, n_updates=reps, lambda_loc=0.0, seed=0),
    }


def measure(work: dict, threads: list[int], rounds: int, reps: int) -> dict:
    """Median milliseconds per unit of each work at each thread count."""
    times: dict = {name: {n: [] for n in threads} for name in work}
    for _ in range(rounds):
        for name, fn in work.items():
            for n in threads:
                with torch_threads(n):
                    fn()  # warm-up
                    start = time.perf_counter()
                    fn()
                    times[name][n].append((time.perf_counter() - start) / reps * 1000)
    return {name: {str(n): round(float(np.median(v)), 1) for n, v in per.items()} for name, per in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", nargs="+", type=int, default=[1, os.cpu_count() or 2])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--reps", type=int, default=5, help="units of work per timing")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "threads.json"))
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.reps = 1, 2
    work = make_work(args.reps)
    results = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores (shared with other jobs while measured)",
        "args": vars(args),
        "unit": "ms per policy update / explainer update / adapt step (median over rounds)",
    }
    for condition in ("as_is", "plus_one_busy_process"):
        busy = None
        if condition == "plus_one_busy_process":
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            load = os.getloadavg()
            figures = measure(work, args.threads, args.rounds, args.reps)
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
        results[condition] = {"load_average_at_start": load, "ms": figures}
        for name, per in figures.items():
            slowest, fastest = max(per.values()), min(per.values())
            print(
                f"{condition:22s} {name:9s} "
                + "  ".join(f"{n} thread(s): {ms:7.1f} ms" for n, ms in per.items())
                + f"  (x{slowest / fastest:.1f})",
                flush=True,
            )
    save_json(results, args.out)


if __name__ == "__main__":
    main()
