"""Train a multi-task model further on some of its sources: can the shared network hold a task's solution?

    python benchmarks/source_alone.py results/spread_paper/runs/mattar_seed0/model.zip \\
        --task mattar/Spread-4-v0 --steps 60000 --every 10000 --episodes 128
    python benchmarks/source_alone.py results/spread_paper/runs/mattar_seed0/model.zip \\
        --task mattar/Spread-2-v0 mattar/Spread-4-v0 mattar/Spread-7-v0 mattar/Spread-9-v0 \\
        --learning-rate 2e-4 --steps 200000 --every 50000 --episodes 128 --name seed0-all-lr2e-4

Loads a trained model, then trains on the ``--task`` tasks only (their own z; the other sources get no
update), with exploration at its final epsilon from the start (the loaded policy is not a new one), fresh
episode buffers (``model.zip`` holds none) and the model's own settings otherwise, or ``--learning-rate``.
Every ``--every`` steps it evaluates each of those tasks greedily on ``--episodes`` episodes.

- One task: if it climbs fast once it has the updates to itself, the network can represent its solution
  and what held it back in the multi-task run was the other tasks (their share of the updates, or their
  gradients); if it stays, the shortfall is in the network or the settings.
- All the sources at a smaller learning rate (and the same at the model's own rate, the control): if a
  task that plateaued climbs at the smaller step, the plateau was the step size (the policy jumping
  around a solution it can represent), and a decaying learning rate is what the multi-task run needs.

Writes ``benchmarks/results/source_alone/<name>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from stable_baselines3.common.callbacks import BaseCallback

from sb3_mattar import MATTAR

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "source_alone")


class _Curve(BaseCallback):
    """Greedy success every ``every`` steps (evaluation time kept apart from training time)."""

    def __init__(self, tasks: list[str], every: int, episodes: int, seed: int) -> None:
        super().__init__(verbose=0)
        self.tasks, self.every, self.episodes, self.seed = tasks, every, episodes, seed
        self.points: list[dict] = []
        self.eval_s, self._next, self._start = 0.0, every, time.perf_counter()

    def record(self, model: MATTAR, steps: int) -> None:
        start = time.perf_counter()
        success = {}
        for task in self.tasks:
            result = model.evaluate(task, n_episodes=self.episodes, deterministic=True, seed=self.seed)
            success[task] = float(result["success_rate"])
        self.eval_s += time.perf_counter() - start
        train_s = time.perf_counter() - self._start - self.eval_s
        point = {"steps": steps, "train_s": round(train_s, 1), "updates": int(model._n_updates), "success": success}
        self.points.append(point)
        print(json.dumps(point), flush=True)

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self.record(self.model, self.num_timesteps)
            self._next += self.every
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="a saved MATTAR model (model.zip)")
    parser.add_argument("--task", nargs="+", required=True, help="the source task(s) to train on")
    parser.add_argument("--learning-rate", type=float, help="a constant learning rate (default: the model's own)")
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--every", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--seed", type=int, default=7, help="seed of the evaluation episodes")
    parser.add_argument("--name", help="output name (default: from the model's folder and the task)")
    args = parser.parse_args()
    model = MATTAR.load(args.model)
    for task in args.task:
        if task not in model.task_ids:
            parser.error(f"{task!r} is not a task of this model: {model.task_ids}")
    if args.learning_rate is not None:
        if args.learning_rate <= 0:
            parser.error(f"--learning-rate must be > 0, got {args.learning_rate}")
        model.learning_rate = args.learning_rate
        model._setup_lr_schedule()
    # a trained policy: explore at the final epsilon, not from 1.0 as a new runner would
    model.exploration_steps = 1
    curve = _Curve(args.task, args.every, args.episodes, args.seed)
    curve.record(model, 0)
    start_updates = int(model._n_updates)
    model.learn(args.steps, callback=curve, env=args.task, reset_num_timesteps=True)
    tasks = "-".join(task.split("/")[-1] for task in args.task)
    name = args.name or f"{os.path.basename(os.path.dirname(os.path.abspath(args.model)))}-{tasks}"
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, f"{name}.json")
    settings = {"model": args.model, "tasks": args.task, "steps": args.steps, "episodes": args.episodes}
    settings["learning_rate"] = args.learning_rate  # None: the model's own
    with open(path, "w") as f:
        json.dump({**settings, "start_updates": start_updates, "points": curve.points, "load": os.getloadavg()}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
