"""What float16 buffer storage costs on SMAX: rounding error of observations and states, and bytes per episode.

    python benchmarks/smax_float16.py [--maps 5m 10m_vs_11m] [--steps 2000]

For each map it collects random-policy transitions, rounds observations and states to float16 and
back, and prints the largest absolute and relative rounding error beside the value range, and the
buffer's bytes per episode as float32 and float16 (the benchmark's ``paper`` profile stores SMAX
episodes as float16). Writes ``benchmarks/results/smax_float16.json``.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from sb3_mattar.common.tasks import get_layout, make_task_vec_env, task_episode_limit
from sb3_mattar.mattar.buffers import EpisodeBuffer
from sb3_mattar.mattar.transitions import collect_random_transitions

HERE = os.path.dirname(os.path.abspath(__file__))


def rounding(values: np.ndarray) -> dict[str, float]:
    """Range of ``values`` and the largest error of a float16 round trip (absolute, and relative to |value|)."""
    back = values.astype(np.float16).astype(np.float32)
    err = np.abs(back - values)
    nonzero = np.abs(values) > 1e-6
    return {
        "min": float(values.min()),
        "max": float(values.max()),
        "max_abs_error": float(err.max()),
        "max_rel_error": float((err[nonzero] / np.abs(values[nonzero])).max()) if nonzero.any() else 0.0,
    }


def measure(smax_map: str, steps: int) -> dict[str, object]:
    task = f"mattar/SMAX-{smax_map}-v0"
    vec_env = make_task_vec_env(task, n_envs=8)
    try:
        layout, limit = get_layout(vec_env), task_episode_limit(vec_env)
        data = collect_random_transitions(vec_env, steps, seed=0, task_id=task)
    finally:
        vec_env.close()
    return {
        "obs": rounding(data.obs),
        "state": rounding(data.state),
        "episode_bytes_float32": EpisodeBuffer.episode_bytes(layout, limit, np.float32),
        "episode_bytes_float16": EpisodeBuffer.episode_bytes(layout, limit, np.float16),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", nargs="+", default=["5m", "10m_vs_11m", "3s5z_vs_3s6z"])
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    results = {}
    for smax_map in args.maps:
        results[smax_map] = measure(smax_map, args.steps)
        print(smax_map, json.dumps(results[smax_map]), flush=True)
    out = os.path.join(HERE, "results", "smax_float16.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"steps": args.steps, "maps": results}, f, indent=1)
    print("wrote", out)


if __name__ == "__main__":
    main()
