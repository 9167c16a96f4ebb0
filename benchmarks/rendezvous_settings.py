"""The sparse-reward rendezvous task of the tests under two sets of hyperparameters: greedy success against steps.

    python benchmarks/rendezvous_settings.py                      # library defaults against Spread's settings
    python benchmarks/rendezvous_settings.py --settings '{}' '{"gamma": 0.9}' --seeds 0 1 2

``tests/_rendezvous.py`` (2 agents meet on a corner of a 4x4 grid, reward 1 only then, 30 steps, flat
observations) is what the test suite learns at the defaults in 40k steps. For each settings dict and seed this
trains ``MATTAR("PINPolicy", ..., use_task_rep=False, seed=seed, **settings)`` on 8 copies and evaluates 64
greedy episodes (seed 123) every ``--every`` steps. Prints one line per point; writes
``benchmarks/results/rendezvous_settings.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from typing import Any

from _common import save_json

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "benchmarks", "results", "rendezvous_settings.json")
SPREAD = '{"gamma": 0.95, "learning_rate": 1e-3}'


def make_env() -> Any:
    from sb3_mattar.common.team_env import TeamEnv
    from tests._rendezvous import Rendezvous

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "declares no entity layout": the flat fallback is the point
        return TeamEnv(Rendezvous(), episode_limit=30)


def curve(settings: dict[str, Any], seed: int, steps: int, every: int) -> dict[str, Any]:
    """Greedy success on 64 episodes every ``every`` steps of one run."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_mattar import MATTAR

    model = MATTAR("PINPolicy", DummyVecEnv([make_env] * 8), use_task_rep=False, seed=seed, **settings)
    start, points = time.perf_counter(), []
    for done in range(every, steps + 1, every):
        model.learn(every, reset_num_timesteps=False)
        success = model.evaluate(DummyVecEnv([make_env] * 8), n_episodes=64, seed=123)["success_rate"]
        points.append({"steps": done, "success": round(float(success), 3), "elapsed_s": round(time.perf_counter() - start)})
        print(json.dumps(settings), f"seed {seed}", points[-1], flush=True)
    return {"seed": seed, "points": points}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="+", default=["{}", SPREAD], help="MATTAR keyword dicts as JSON")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--every", type=int, default=10_000)
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args()
    sys.path.insert(0, ROOT)  # tests._rendezvous
    runs = [
        {"settings": json.loads(s), **curve(json.loads(s), seed, args.steps, args.every)}
        for s in args.settings
        for seed in args.seeds
    ]
    save_json({"command": " ".join(["python", *sys.argv]), "runs": runs}, args.out)


if __name__ == "__main__":
    main()
