"""Cost of the input checks during training: collection and updates with the checks on and off.

The checks (issue 15) are: the action-mask values of every vectorised step, the finished
episode's observations / states / rewards / masks before it is stored, and the TD loss and
gradient norm of every update before the optimizer step. This script times, in one process and
alternating, ``learn()`` collecting without updates and ``train()`` alone, once as shipped and
once with the checks replaced by no-ops, so a loaded machine slows both alike. The ratio is
``time with checks / time without``.

    python benchmarks/check_overhead.py                       # MPESpread-3 and Spread-4, 5 rounds
    python benchmarks/check_overhead.py --rounds 9 --steps 20000

Prints the figures and writes ``benchmarks/results/check_overhead.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time
from collections.abc import Iterator

import torch as th
from _common import save_json  # noqa: E402  (the benchmarks folder)

import sb3_mattar.mattar.mattar as mattar_module
from sb3_mattar import MATTAR
from sb3_mattar.mattar.buffers import EpisodeBuffer

TASKS = ("mattar/MPESpread-3-v0", "mattar/Spread-4-v0")


@contextlib.contextmanager
def checks_off() -> Iterator[None]:
    """Replace the training-time checks by no-ops."""
    saved = mattar_module.mask_values_ok, EpisodeBuffer._check_episode, MATTAR._check_update
    mattar_module.mask_values_ok = lambda mask: True
    EpisodeBuffer._check_episode = lambda self, i: None
    MATTAR._check_update = lambda self, *args: None
    try:
        yield
    finally:
        mattar_module.mask_values_ok, EpisodeBuffer._check_episode, MATTAR._check_update = saved


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(task: str, steps: int, updates: int, rounds: int, n_envs: int) -> dict:
    # collection only: a batch larger than what the buffer will hold in this run, so no update runs
    collect = MATTAR("PINPolicy", task, n_envs=n_envs, use_task_rep=False, buffer_size=100_000, batch_size=100_000, seed=0)
    train = MATTAR("PINPolicy", task, n_envs=n_envs, use_task_rep=False, batch_size=32, seed=0)
    train.learn(40 * train.get_task(task).episode_limit)  # fill past one batch
    collect.learn(steps)  # warm up
    times: dict[str, list[float]] = {"collect_on": [], "collect_off": [], "train_on": [], "train_off": []}
    for _ in range(rounds):
        for mode in ("on", "off"):
            with checks_off() if mode == "off" else contextlib.nullcontext():
                times[f"collect_{mode}"].append(timed(lambda: collect.learn(steps, reset_num_timesteps=False)))
                times[f"train_{mode}"].append(timed(lambda: train.train(updates)))
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "task": task,
        "n_envs": n_envs,
        "collect_env_steps_per_s_checks_on": round(steps / med["collect_on"], 1),
        "collect_env_steps_per_s_checks_off": round(steps / med["collect_off"], 1),
        "collect_time_ratio_on_over_off": round(med["collect_on"] / med["collect_off"], 4),
        "ms_per_update_checks_on": round(med["train_on"] / updates * 1000, 3),
        "ms_per_update_checks_off": round(med["train_off"] / updates * 1000, 3),
        "update_time_ratio_on_over_off": round(med["train_on"] / med["train_off"], 4),
        "rounds": rounds,
        "collect_seconds": {k: [round(x, 3) for x in v] for k, v in times.items() if k.startswith("collect")},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--steps", type=int, default=8_000, help="env steps collected per timed learn() call")
    parser.add_argument("--updates", type=int, default=10, help="updates per timed train() call")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "check_overhead.json"))
    args = parser.parse_args()
    th.set_num_threads(1)
    results = []
    for task in args.tasks:
        r = measure(task, args.steps, args.updates, args.rounds, args.n_envs)
        results.append(r)
        print(
            f"{task:24s} collection {r['collect_env_steps_per_s_checks_on']:9.1f} env-steps/s with checks, "
            f"{r['collect_env_steps_per_s_checks_off']:9.1f} without (time ratio {r['collect_time_ratio_on_over_off']}); "
            f"update {r['ms_per_update_checks_on']:.2f} / {r['ms_per_update_checks_off']:.2f} ms "
            f"(ratio {r['update_time_ratio_on_over_off']})",
            flush=True,
        )
    payload = {
        "benchmark": "check_overhead",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
        "torch": th.__version__,
        "settings": {"steps": args.steps, "updates": args.updates, "rounds": args.rounds, "torch_threads": 1},
        "results": results,
    }
    save_json(payload, args.out)


if __name__ == "__main__":
    main()
