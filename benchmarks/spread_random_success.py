"""Success rate of the uniform random policy on grid Spread-N: how rare the sparse reward is.

Each episode is one copy of the batched core, so all the episodes of a task run in one batch until the
step limit; actions are uniform among the available ones (``sample_masked_actions``, the policy of
phase 1's random-policy data). The copies' seeds are ``seed, seed + 1, ...``, so a run repeats exactly.
Each rate comes with its standard error and a 95% Wilson interval.

    python benchmarks/spread_random_success.py [--agents 2 3 4 5 6 7 8 9] [--episodes 10000] [--seed 0]

Writes ``benchmarks/results/spread_random_success.json`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar.benchmark.spec import git_commit
from sb3_mattar.envs import make_parallel_env
from sb3_mattar.mattar.transitions import sample_masked_actions

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "spread_random_success.json")


def random_success(task: str, episodes: int, seed: int = 0) -> dict:
    """Run ``episodes`` random-policy episodes of ``task`` to their end; their success rate and lengths.

    :param task: a grid task id (its PettingZoo env has a batched ``core``).
    :param episodes: number of episodes (one batch of that many copies).
    :param seed: first copy seed; also seeds the actions.
    """
    core = make_parallel_env(task).core.spawn(episodes)
    core.reset(seeds=[seed + i for i in range(episodes)])
    rng = np.random.default_rng(seed)
    done, success, length = np.zeros(episodes, bool), np.zeros(episodes, bool), np.zeros(episodes, np.int64)
    start = time.perf_counter()
    while not done.all():
        # finished copies keep stepping (the core does not reset them); their results are already recorded
        _, terminated, truncated, succeeded = core.step(sample_masked_actions(core.action_mask(), rng))
        ends = (terminated | truncated) & ~done
        success[ends], length[ends] = succeeded[ends], core.t[ends]
        done |= ends
    n, p = episodes, float(success.mean())
    z = 1.96  # 95% Wilson score interval
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return {
        "success": round(p, 4),
        "stderr": round(float(np.sqrt(p * (1 - p) / n)), 4),
        "ci95": [round(centre - half, 4), round(centre + half, 4)],
        "successes": int(success.sum()),
        "episodes": n,
        "mean_length": round(float(length.mean()), 2),
        "mean_success_length": round(float(length[success].mean()), 2) if success.any() else None,
        "episode_limit": int(core.episode_limit),
        "grid_size": int(core.grid_size),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=list(range(2, 10)), help="team sizes N of Spread-N")
    parser.add_argument("--episodes", type=int, default=10_000, help="episodes per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args()
    results = {}
    for n in args.agents:
        task = f"mattar/Spread-{n}-v0"
        results[task] = random_success(task, args.episodes, args.seed)
        row = results[task]
        tally = f"{row['successes']}/{row['episodes']}"
        print(f"{task}: {row['success']:.4f} +- {row['stderr']:.4f} ({tally}, {row['seconds']} s)")
    payload = {
        "what": "success rate of uniformly random available actions, one episode per seed, run to the step limit",
        "command": "python benchmarks/spread_random_success.py " + " ".join(
            [f"--agents {' '.join(map(str, args.agents))}", f"--episodes {args.episodes}", f"--seed {args.seed}"]
        ),
        "commit": git_commit(),
        "python": platform.python_version(),
        "results": results,
    }
    save_json(payload, args.out)


if __name__ == "__main__":
    main()
