"""Capacity probe for Spread's assignment: can the agent network predict the move toward *its* landmark?

The nearest-landmark probe (tests/test_policies.py) asks for the move toward the nearest landmark,
which the per-type embeddings made easy (>= 0.96). Spread's success needs more: an assignment of
landmarks to agents that every agent computes alike from its own view. Here the label is the move
toward the landmark the agent gets under the optimal one-to-one assignment (least total Manhattan
distance), computed from the agent's own observation (on Spread-4 every entity is in sight).
Samples whose optimal assignment is not unique, or whose move is ambiguous (a diagonal), are dropped.

    python benchmarks/assignment_probe.py [--task mattar/Spread-4-v0] [--steps 4000] [--set n_heads=4 ...]

Each ``--set`` is one more network (``PINPolicy`` keyword overrides, ``;`` between several); the
defaults always run first. Writes ``benchmarks/results/assignment_probe.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time

import numpy as np
import torch as th

from sb3_mattar.common.tasks import get_layout
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.mattar.policies import PINPolicy

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "assignment_probe.json")


def random_observations(task: str, steps: int, seed: int) -> tuple[np.ndarray, object, object]:
    """Per-agent observations ``[M, obs_dim]`` of uniformly random available actions."""
    rng = np.random.default_rng(seed)
    vec = make_team_vec_env(task, n_envs=8, seed=seed)
    layout = get_layout(vec)
    obs, samples = vec.reset(), []
    for _ in range(steps):
        samples.append(obs["obs"].reshape(-1, layout.obs_dim))
        mask = obs["action_mask"].astype(bool)
        obs, *_ = vec.step(np.where(mask, rng.random(mask.shape), -1.0).argmax(-1))
    return np.concatenate(samples), layout, vec


def assignment_moves(x: np.ndarray, layout) -> tuple[np.ndarray, np.ndarray, float]:
    """The move toward the agent's landmark under the optimal assignment, which samples are unambiguous,
    and how often that landmark is also the agent's nearest one."""
    _, groups, _ = layout.split_obs(x)
    allies, landmarks = groups["ally"], groups["landmark"]
    if not ((allies[..., 0] > 0).all() and (landmarks[..., 0] > 0).all()):
        raise ValueError("the probe needs every entity in sight (Spread-2/3/4/5/6)")
    agents = np.concatenate([np.zeros((len(x), 1, 2)), allies[..., 1:]], axis=1)  # the agent itself first
    marks = landmarks[..., 1:]
    n = agents.shape[1]
    dist = np.abs(agents[:, :, None] - marks[:, None]).sum(-1)  # [M, agents, landmarks]
    perms = np.array(list(itertools.permutations(range(n))))
    costs = dist[:, np.arange(n)[None, :], perms].sum(-1)  # [M, permutations]
    best, ranked = costs.argmin(1), np.sort(costs, axis=1)
    mine = perms[best, 0]
    target = marks[np.arange(len(x)), mine]
    d_row, d_col = target[:, 0], target[:, 1]
    moves = np.where(np.abs(d_row) > np.abs(d_col), np.where(d_row < 0, 1, 2), np.where(d_col < 0, 3, 4))
    moves = np.where(np.abs(d_row) + np.abs(d_col) < 1e-6, 0, moves)
    diagonal = (np.abs(np.abs(d_row) - np.abs(d_col)) < 1e-6) & (np.abs(d_row) > 1e-6)
    ok = (ranked[:, 1] - ranked[:, 0] > 1e-6) & ~diagonal
    return moves, ok, float((dist[:, 0].argmin(1) == mine)[ok].mean())


def fit(vec, layout, x: th.Tensor, y: th.Tensor, steps: int, kwargs: dict, seed: int) -> dict:
    """Train one agent network supervised (Adam 1e-3, batches of 256); train and test accuracy."""
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = PINPolicy(vec.observation_space, vec.action_space, lambda _: 1e-3, layout=layout, use_task_rep=False, **kwargs)
    agent = net.agent_net
    optimizer = th.optim.Adam(agent.parameters(), lr=1e-3)
    split = int(0.8 * len(x))
    start = time.perf_counter()
    for _ in range(steps):
        idx = th.as_tensor(rng.integers(0, split, 256))
        loss = th.nn.functional.cross_entropy(agent(x[idx], layout, None)[0][:, 0, 0], y[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        train = (agent(x[:4000], layout, None)[0][:, 0, 0].argmax(-1) == y[:4000]).float().mean().item()
        test = (agent(x[split:], layout, None)[0][:, 0, 0].argmax(-1) == y[split:]).float().mean().item()
    seconds = round(time.perf_counter() - start)
    return {"policy_kwargs": kwargs, "train": round(train, 3), "test": round(test, 3), "seconds": seconds}


def _parse_set(text: str) -> dict:
    out = {}
    for item in filter(None, text.split(";")):
        key, value = item.split("=", 1)
        out[key.strip()] = json.loads(value)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="mattar/Spread-4-v0")
    parser.add_argument("--steps", type=int, default=4000, help="Adam steps per network")
    parser.add_argument("--rollout-steps", type=int, default=1500, help="random-policy steps of 8 envs")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE[;KEY=VALUE]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args()
    th.set_num_threads(1)
    x, layout, vec = random_observations(args.task, args.rollout_steps, args.seed)
    moves, ok, same = assignment_moves(x, layout)
    xs, ys = th.as_tensor(x[ok])[:, None, None, :], th.as_tensor(moves[ok])
    print(f"{args.task}: {int(ok.sum())} unambiguous samples; the assigned landmark is the nearest in {same:.2f}")
    rows = []
    for kwargs in [{}, *map(_parse_set, args.set)]:
        rows.append(fit(vec, layout, xs, ys, args.steps, kwargs, args.seed))
        print(json.dumps(rows[-1]), flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"args": vars(args), "samples": int(ok.sum()), "assigned_is_nearest": same, "rows": rows}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
