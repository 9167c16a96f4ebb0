"""Joint env-steps per second of our task families with random valid actions.

One joint step = every agent of one env acts once. Modes:

- ``pettingzoo``: one PettingZoo ParallelEnv (dict API, actions from ``infos[agent]["action_mask"]``)
- ``team_env``: one TeamEnv (``gym.make``), the gymnasium view SB3 sees
- ``vec8``: ``make_team_vec_env(task, n_envs=8)``: a batched TeamVecEnv for the numpy families
  (``MPESpread-3`` included), a DummyVecEnv of 8 TeamEnvs for mpe2 itself (``MPE2Spread``, no batched core)
- ``dummy8``: DummyVecEnv of 8 Monitor-wrapped TeamEnvs, for comparison

Actions are drawn uniformly among the available ones with one numpy call per step (argmax of masked
pre-drawn uniforms), so the figures are dominated by the envs. Usage::

    python benchmarks/env_throughput.py [--quick] [--seconds 2.0] [--out benchmarks/results/env_throughput.json]
    python benchmarks/env_throughput.py --tasks MPESpread-3 "mpe2 N=3"  # re-measure these, merged into --out
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import gymnasium as gym
import numpy as np
from _common import RandomValid, save_json, timed  # noqa: E402  (the benchmarks folder)
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_mattar  # noqa: F401  (registers the ids)
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.envs import make_parallel_env

TASKS = {
    "Spread-4": "mattar/Spread-4-v0",
    "Spread-9": "mattar/Spread-9-v0",
    "Gather-15": "mattar/Gather-15-v0",
    "Navigation": "mattar/Navigation-0-v0",
    "MPESpread-3": "mattar/MPESpread-3-v0",
    "mpe2 N=3": "mattar/MPE2Spread-3-v0",
    "mpe2 N=9": "mattar/MPE2Spread-9-v0",
}
MODES = ("pettingzoo", "team_env", "vec8", "dummy8")
TARGETS = {("Spread-9", "pettingzoo"): 5_000, ("Spread-9", "vec8"): 30_000}


def bench_pettingzoo(task: str, seconds: float) -> float:
    env = make_parallel_env(task)
    agents = env.possible_agents
    n_actions = env.action_space(agents[0]).n
    sample = RandomValid((len(agents), n_actions))
    full = np.ones((len(agents), n_actions))
    state = {"infos": env.reset(seed=0)[1]}

    def step() -> int:
        if not env.agents:
            state["infos"] = env.reset()[1]
        infos = state["infos"]
        mask = np.stack([infos[a]["action_mask"] for a in agents]) if "action_mask" in infos[agents[0]] else full
        actions = sample(mask)
        state["infos"] = env.step(dict(zip(agents, actions.tolist(), strict=True)))[4]
        return 1

    return timed(step, seconds)


def bench_team_env(task: str, seconds: float) -> float:
    env = gym.make(task)
    obs, _ = env.reset(seed=0)
    sample = RandomValid(obs["action_mask"].shape)
    state = {"obs": obs}

    def step() -> int:
        obs, _, terminated, truncated, _ = env.step(sample(state["obs"]["action_mask"]))
        state["obs"] = env.reset()[0] if terminated or truncated else obs
        return 1

    return timed(step, seconds)


def bench_vec(task: str, seconds: float, dummy: bool, n_envs: int = 8) -> float:
    if dummy:
        vec = make_team_vec_env(task, n_envs=n_envs, seed=0, vec_env_cls=DummyVecEnv)
    else:
        vec = make_team_vec_env(task, n_envs=n_envs, seed=0)
    state = {"obs": vec.reset()}
    sample = RandomValid(state["obs"]["action_mask"].shape)

    def step() -> int:
        state["obs"] = vec.step(sample(state["obs"]["action_mask"]))[0]
        return n_envs

    return timed(step, seconds)


def _machine(load_before: tuple[float, ...]) -> dict[str, object]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
    }


def _targets(results: dict[str, dict[str, float]]) -> dict[str, dict[str, object]]:
    return {
        f"{name} {mode}": {"target": target, "measured": results[name][mode], "met": results[name][mode] >= target}
        for (name, mode), target in TARGETS.items()
        if name in results
    }


def _merge(path: str, results: dict[str, dict[str, float]], update: dict[str, object]) -> dict[str, object]:
    """The record at ``path`` with the re-measured ``results`` replacing its entries of the same names."""
    with open(path) as file:
        record = json.load(file)
    record["results"].update(results)
    # task ids as they are named now (the measurements of the other entries are kept as they were)
    record["tasks"] = {name: TASKS.get(name, task) for name, task in record["tasks"].items()}
    record["tasks"].update({name: TASKS[name] for name in results})
    record["targets"] = _targets(record["results"])
    record.setdefault("updates", []).append(update)
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="0.3 s per measurement (a smoke run)")
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds per measurement")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "env_throughput.json"))
    parser.add_argument(
        "--tasks", nargs="+", choices=list(TASKS), help="measure only these; their entries replace those of an existing --out"
    )
    args = parser.parse_args()
    seconds = 0.3 if args.quick else args.seconds
    names = args.tasks or list(TASKS)

    runners = {
        "pettingzoo": bench_pettingzoo,
        "team_env": bench_team_env,
        "vec8": lambda task, s: bench_vec(task, s, dummy=False),
        "dummy8": lambda task, s: bench_vec(task, s, dummy=True),
    }
    load_before = os.getloadavg()
    results: dict[str, dict[str, float]] = {}
    print(f"joint env-steps/s, random valid actions, {seconds:g} s per cell, load average {load_before[0]:.2f}")
    print(f"{'task':<12}" + "".join(f"{mode:>12}" for mode in MODES))
    for name in names:
        results[name] = {mode: round(runners[mode](TASKS[name], seconds), 1) for mode in MODES}
        print(f"{name:<12}" + "".join(f"{results[name][mode]:>12,.0f}" for mode in MODES), flush=True)
    targets = _targets(results)
    for key, value in targets.items():
        print(f"target {key}: >= {value['target']:,} -> {value['measured']:,.0f} ({'met' if value['met'] else 'NOT met'})")
    date = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    if args.tasks and os.path.exists(args.out):
        update = {"date": date, "tasks": names, "seconds_per_measurement": seconds, "machine": _machine(load_before)}
        record = _merge(args.out, results, update)
    else:
        record = {
            "benchmark": "env_throughput",
            "unit": "joint env-steps per second",
            "date": date,
            "seconds_per_measurement": seconds,
            "machine": _machine(load_before),
            "tasks": {name: TASKS[name] for name in names},
            "results": results,
            "targets": targets,
        }
    save_json(record, args.out)


if __name__ == "__main__":
    main()
