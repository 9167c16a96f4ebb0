"""Do the sources' gradients pull a multi-task model apart? Cosines between per-task TD-loss gradients.

    python benchmarks/interference.py results/spread_paper/runs/mattar_seed0/model.zip \\
        --tasks mattar/Spread-2-v0 mattar/Spread-4-v0 mattar/Spread-7-v0 mattar/Spread-9-v0 --probe mattar/Spread-4-v0

Loads a trained model and fills fresh episode buffers of every ``--tasks`` task with its own exploration
(epsilon at its final value, no update). Then, on the shared parameters (agent network and mixer), it
takes the gradient of each task's TD loss on ``--batches`` independent batches (each the task's usual
batch size) and prints the mean cosine between:

- two batches of the ``--probe`` task (how much one task's own batches agree: the baseline), and
- a batch of the probe task and a batch of each other task.

A cross-task cosine near the same-task one means the other tasks push the weights the probe's way; near
0 means their updates are noise to it; below 0 means each of their updates undoes some of the probe's.
The gradient norms are printed too (an update's size is clipped, so a task with a much larger gradient
also takes more of each update's step). Writes ``benchmarks/results/interference/<name>.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

import numpy as np
import torch as th

from sb3_mattar import MATTAR

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "interference")


def task_gradient(model: MATTAR, task: str, rng: np.random.Generator) -> th.Tensor:
    """The flattened gradient of ``task``'s TD loss on one fresh batch, over the online parameters."""
    runner = model._runner(task)
    n = model.task_batch_size(task)
    batch = runner.buffer.sample(n, rng)
    loss, _ = model._td_loss(batch, runner.info.layout, model._group_z([runner], n))
    params = model.policy.online_parameters()
    grads = th.autograd.grad(loss, params, allow_unused=True)
    return th.cat([(g if g is not None else th.zeros_like(p)).reshape(-1) for g, p in zip(grads, params, strict=True)])


def mean_cosine(a: list[th.Tensor], b: list[th.Tensor], same: bool) -> float:
    """Mean cosine over pairs of gradients (distinct pairs when both lists are one task's)."""
    pairs = itertools.combinations(range(len(a)), 2) if same else itertools.product(range(len(a)), range(len(b)))
    return float(np.mean([th.nn.functional.cosine_similarity(a[i], b[j], dim=0).item() for i, j in pairs]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="a saved MATTAR model (model.zip)")
    parser.add_argument("--tasks", nargs="+", required=True, help="the source tasks")
    parser.add_argument("--probe", required=True, help="the task whose gradient the others are compared with")
    parser.add_argument("--episodes", type=int, default=128, help="episodes collected per task")
    parser.add_argument("--batches", type=int, default=8, help="gradient batches per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", help="output name (default: from the model's folder)")
    args = parser.parse_args()
    if args.probe not in args.tasks:
        parser.error(f"--probe {args.probe!r} must be one of --tasks")
    model = MATTAR.load(args.model, seed=args.seed)
    for task in args.tasks:
        if task not in model.task_ids:
            parser.error(f"{task!r} is not a task of this model: {model.task_ids}")
    model.exploration_steps = 1  # a trained policy: its final epsilon from the first step
    model.gradient_steps = 0  # collect only: the weights stay those of the file
    model.set_env(args.tasks)
    while min(len(model.get_task_buffer(t)) for t in args.tasks) < args.episodes:
        model.learn(2_000, reset_num_timesteps=False)
    rng = np.random.default_rng(args.seed)
    model.policy.set_training_mode(True)
    grads = {t: [task_gradient(model, t, rng) for _ in range(args.batches)] for t in args.tasks}
    probe = grads[args.probe]
    result = {
        "model": args.model,
        "probe": args.probe,
        "episodes": {t: int(len(model.get_task_buffer(t))) for t in args.tasks},
        "batches": args.batches,
        "grad_norm": {t: float(np.mean([g.norm().item() for g in gs])) for t, gs in grads.items()},
        "cosine_with_probe": {t: mean_cosine(probe, gs, same=t == args.probe) for t, gs in grads.items()},
    }
    print(json.dumps(result, indent=1))
    name = args.name or os.path.basename(os.path.dirname(os.path.abspath(args.model)))
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, f"{name}.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
