"""One task learnt alone (no task representation): greedy success against env steps, for quick A/B runs.

    python benchmarks/single_task.py --task mattar/Spread-4-v0 --steps 100000 --set gamma=0.95
    python benchmarks/single_task.py --task mattar/Spread-2-v0 --steps 40000 --every 10000 \
        --set "policy_kwargs={'last_action': False}" --tag no_last_action

Evaluates ``--episodes`` greedy episodes every ``--every`` steps (evaluation time excluded from the
wall-clock), prints a JSON line per point and writes them to ``--out`` (default:
``benchmarks/results/single_task/<task>-<tag>-seed<k>.json``).
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import subprocess
import time

from stable_baselines3.common.callbacks import BaseCallback

from sb3_mattar import MATTAR

HERE = os.path.dirname(os.path.abspath(__file__))


def _overrides(pairs: list[str]) -> dict:
    """``KEY=VALUE`` pairs as constructor overrides (values as Python literals when they parse)."""
    out = {}
    for pair in pairs:
        key, _, text = pair.partition("=")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


class _Curve(BaseCallback):
    def __init__(self, task: str, every: int, episodes: int) -> None:
        super().__init__()
        self.task, self.every, self.episodes = task, every, episodes
        self.points: list[dict] = []
        self.next, self.paused, self.start = every, 0.0, time.perf_counter()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next:
            pause = time.perf_counter()
            success = self.model.evaluate(self.task, n_episodes=self.episodes, seed=123)["success_rate"]
            self.paused += time.perf_counter() - pause
            wall = time.perf_counter() - self.start - self.paused
            point = {"steps": int(self.num_timesteps), "wall_s": round(wall, 1), "success": success}
            print(json.dumps(point), flush=True)
            self.points.append(point)
            self.next += self.every
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="mattar/Spread-4-v0")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--every", type=int, default=25_000)
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a MATTAR constructor override")
    parser.add_argument("--tag", default="default")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    kwargs = _overrides(args.set)
    # the commit whose code runs: read now, not after a run of an hour in which HEAD may move
    commit = subprocess.run(["git", "-C", HERE, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    model = MATTAR("PINPolicy", [args.task], seed=args.seed, use_task_rep=False, n_threads=1, **kwargs)
    curve = _Curve(args.task, args.every, args.episodes)
    model.learn(args.steps, callback=curve)
    name = f"{args.task.split('/')[-1]}-{args.tag}-seed{args.seed}.json"
    out = args.out or os.path.join(HERE, "results", "single_task", name)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"args": vars(args), "overrides": kwargs, "commit": commit, "curve": curve.points}, f, indent=1)
    print(f"saved {out}")


if __name__ == "__main__":
    main()
