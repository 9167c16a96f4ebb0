"""Why greedy episodes fail on a grid task: frozen teams (deadlocks) against teams that keep moving.

For the failed episodes it also reports how far the team got: the agents matched one-to-one to
landmarks within reach at the last step (``matched``: a histogram), and how many distinct cells an
agent visited over the last ``--window`` steps (``cells_visited``: 1 is standing still).

Loads a model or a training checkpoint, runs ``--episodes`` greedy episodes of each task in one batch
and, for the failed ones, counts the episodes whose agents all stood still over the last ``--window``
steps and the share of agents that did. ``--breaker`` also reruns the episodes with a tie breaker: an
agent whose chosen move failed (it did not change cell) takes a random available action next step, an
upper bound of what breaking deadlocks is worth.

    python benchmarks/spread_failures.py runs/learning_speed/spread-mattar-la-gs025-seed0/checkpoint.zip
    python benchmarks/spread_failures.py model.zip --tasks mattar/Spread-2-v0 --breaker

Prints one line per task (and per setting); ``--out`` also writes them as JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_mattar import MATTAR
from sb3_mattar.common.utils import torch_threads
from sb3_mattar.common.vec_env import make_team_vec_env


def run_episodes(model: MATTAR, task: str, n: int, seed: int, breaker: bool, window: int) -> dict:
    """One greedy episode in each of ``n`` copies of ``task``; success and how the failures ended."""
    env = make_team_vec_env(task, n_envs=n, seed=seed)
    core = env.core  # our grid families: agent cells and the step limit
    rng = np.random.default_rng(seed)
    obs, state = env.reset(), None
    starts, done, success = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    failed_move = np.zeros((n, core.n_agents), bool)
    cells, reach = [], []
    for _ in range(core.episode_limit):
        actions, state = model.predict(obs, state, starts, deterministic=True, task_id=task)
        if breaker:
            for i, j in zip(*np.nonzero(failed_move), strict=True):
                actions[i, j] = rng.choice(np.flatnonzero(obs["action_mask"][i, j]))
        before = core.agent_cells.copy()
        cells.append(before)
        reach.append(core._reach_matrix().copy())  # [n, agents, landmarks] before this step
        obs, _, dones, infos = env.step(actions)
        failed_move = (core.agent_cells == before) & (actions != 0) & ~dones[:, None]
        for i in np.flatnonzero(dones & ~done):
            done[i], success[i] = True, bool(infos[i].get("is_success", False))
        starts = dones
    history = np.stack(cells)  # [T, n, agents]: cells during each copy's first episode (and after)
    fails = np.flatnonzero(~success)
    still = (history[-window:, fails] == history[-1, fails]).all(0)  # [fails, agents]
    visited = [len(set(history[-window:, i, a])) for i in fails for a in range(core.n_agents)]
    matched = [_matched(reach[-1][i]) for i in fails]
    return {
        "success": float(success.mean()),
        "failures": int(len(fails)),
        "frozen_teams": float(still.all(1).mean()) if len(fails) else None,
        "frozen_agents": float(still.mean()) if len(fails) else None,
        "cells_visited": float(np.mean(visited)) if len(fails) else None,
        "matched": {str(k): matched.count(k) for k in sorted(set(matched))},
    }


def _matched(reach: np.ndarray) -> int:
    """Agents matched one-to-one to landmarks within reach (``reach [agents, landmarks]``, a maximum matching)."""
    rows, cols = linear_sum_assignment(reach, maximize=True)
    return int(reach[rows, cols].sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a model file (model.save) or a training checkpoint (save_checkpoint)")
    parser.add_argument("--tasks", nargs="+", default=["mattar/Spread-2-v0", "mattar/Spread-4-v0"])
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--window", type=int, default=10, help="steps without a move that make a team frozen")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--breaker", action="store_true", help="also run with the tie breaker")
    parser.add_argument("--out", help="JSON file for the figures")
    args = parser.parse_args()
    try:
        model = MATTAR.load_checkpoint(args.model)
    except ValueError:
        model = MATTAR.load(args.model)
    rows = []
    with torch_threads(1):
        for task in args.tasks:
            for breaker in (False, True) if args.breaker else (False,):
                row = {
                    "task": task,
                    "breaker": breaker,
                    **run_episodes(model, task, args.episodes, args.seed, breaker, args.window),
                }
                print(json.dumps(row), flush=True)
                rows.append(row)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"model": args.model, "args": vars(args), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
