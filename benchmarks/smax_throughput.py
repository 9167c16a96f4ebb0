"""Env-steps per second of the SMAX family (JaxMARL, CPU JAX), single and batched, with random valid actions.

One env-step = every ally of one env acts once (the heuristic enemies act inside the step). Modes:

- ``pettingzoo``: one :class:`~sb3_mattar.envs.smax.SMAXParallelEnv` (dict API, masks from infos)
- ``team_env``: one TeamEnv (``gym.make("mattar/SMAX-<map>-v0")``), what SB3 sees
- ``vec<N>``: ``make_team_vec_env(id, n_envs=N)``: a TeamVecEnv over the batched JAX core, one
  jitted, vmapped call per step (auto-resets included)
- ``jax<N>``: the jitted step of N copies alone, without host copies or Python bookkeeping (the ceiling)

It also reports the JIT compile time of the first reset + step of every (map, copies) pair, which
each new process pays once. Usage::

    python benchmarks/smax_throughput.py [--quick] [--seconds 2.0] [--out benchmarks/results/smax_throughput.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import gymnasium as gym
import numpy as np
from _common import RandomValid, save_json, timed  # noqa: E402  (the benchmarks folder)

import sb3_mattar  # noqa: F401  (registers the ids)
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.envs.smax import SMAXParallelEnv, get_simulator, smax_env_id

MAPS = ("3m", "2s3z", "8m_vs_9m", "3s5z_vs_3s6z")
BATCHES = (8, 64, 256)


def bench_pettingzoo(map_name: str, seconds: float) -> tuple[float, float]:
    start = time.perf_counter()
    env = SMAXParallelEnv(map_name)
    obs, infos = env.reset(seed=0)
    policy = RandomValid((env.core.n_agents, env.core.n_actions), pool=256)
    env.step(dict.fromkeys(env.agents, 4))
    compile_s = time.perf_counter() - start
    state = {"infos": infos}

    def step() -> int:
        if not env.agents:
            _, state["infos"] = env.reset()
        mask = np.stack([state["infos"][a]["action_mask"] for a in env.agents])
        actions = policy(mask)
        _, _, _, _, state["infos"] = env.step(dict(zip(env.agents, actions.tolist(), strict=True)))
        return 1

    return timed(step, seconds, warmup=5, inner=1), compile_s


def bench_team_env(map_name: str, seconds: float) -> float:
    env = gym.make(smax_env_id(map_name))
    obs, _ = env.reset(seed=0)
    layout = env.unwrapped.layout
    policy = RandomValid((layout.n_agents, layout.n_actions), pool=256)
    state = {"obs": obs}

    def step() -> int:
        obs, _, terminated, truncated, _ = env.step(policy(state["obs"]["action_mask"]))
        state["obs"] = env.reset()[0] if terminated or truncated else obs
        return 1

    return timed(step, seconds, warmup=5, inner=1)


def bench_vec(map_name: str, n_envs: int, seconds: float) -> tuple[float, float]:
    start = time.perf_counter()
    vec_env = make_team_vec_env(smax_env_id(map_name), n_envs=n_envs, seed=0)
    obs = vec_env.reset()
    layout = vec_env.get_attr("layout")[0]
    policy = RandomValid((n_envs, layout.n_agents, layout.n_actions), pool=256)
    obs = vec_env.step(policy(obs["action_mask"]))[0]
    compile_s = time.perf_counter() - start
    state = {"obs": obs}

    def step() -> int:
        state["obs"] = vec_env.step(policy(state["obs"]["action_mask"]))[0]
        return n_envs

    return timed(step, seconds, warmup=5, inner=1), compile_s


def bench_jax(map_name: str, n_envs: int, seconds: float) -> float:
    """The jitted batched step alone: stop actions, state kept on the JAX side."""
    import jax

    sim = get_simulator(map_name)
    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    keys, states, _ = sim.reset(keys)
    actions = np.full((n_envs, sim.n_allies), 4, dtype=np.int32)
    carry = {"keys": keys, "states": states}

    def step() -> int:
        out = sim.step(carry["keys"], carry["states"], actions)
        carry["keys"], carry["states"] = out[0], out[1]
        jax.block_until_ready(out[4])
        return n_envs

    return timed(step, seconds, warmup=5, inner=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3m only, 0.5 s per figure")
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per figure")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "smax_throughput.json"))
    args = parser.parse_args()
    maps = MAPS[:1] if args.quick else MAPS
    seconds = 0.5 if args.quick else args.seconds

    results: dict[str, dict[str, float]] = {}
    compile_times: dict[str, dict[str, float]] = {}
    print(f"{'map':>14} {'mode':>10} {'env-steps/s':>12} {'compile s':>10}")
    for map_name in maps:
        row, compiled = {}, {}
        row["pettingzoo"], compiled["1"] = bench_pettingzoo(map_name, seconds)
        row["team_env"] = bench_team_env(map_name, seconds)
        for n_envs in BATCHES:
            row[f"vec{n_envs}"], compiled[str(n_envs)] = bench_vec(map_name, n_envs, seconds)
        row["jax64"] = bench_jax(map_name, 64, seconds)
        for mode, value in row.items():
            copies = "1" if mode in ("pettingzoo", "team_env") else mode.lstrip("vecjax")
            shown = f"{compiled[copies]:10.1f}" if mode.startswith(("pettingzoo", "vec")) else " " * 10
            print(f"{map_name:>14} {mode:>10} {value:12.0f} {shown}", flush=True)
        results[map_name], compile_times[map_name] = row, compiled

    import jax  # imported (quietly) by the simulators already
    import jaxmarl

    payload = {
        "unit": "env-steps/s (one env-step = every ally acts once); compile_s = first reset + step per number of copies",
        "results": {m: {k: round(v, 1) for k, v in r.items()} for m, r in results.items()},
        "compile_s": {m: {k: round(v, 2) for k, v in r.items()} for m, r in compile_times.items()},
        "seconds_per_figure": seconds,
        "jax": jax.__version__,
        "jaxmarl": getattr(jaxmarl, "__version__", "?"),
        "jax_backend": jax.default_backend(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg_1m": os.getloadavg()[0]},
        "note": "CPU shared with other jobs while measured; figures are noisy lower bounds",
    }
    save_json(payload, args.out)


if __name__ == "__main__":
    main()
