"""Cost of the input checks during training: the share of ``learn()`` time spent inside them.

The checks are: the action-mask values of every vectorised step, the finished
episode's observations / states / rewards / masks before it is stored, and the TD loss and
gradient norm of every update before the optimizer step. This script wraps each check in a timer
and runs ``learn()``, once collecting only (a batch larger than the buffer will hold: no update)
and once training as ``benchmarks/train_throughput.py`` does (a batch of 32 episodes, one update
per episode). The figure is ``time inside the checks / time of learn() without them``: both run
in the same process at the same moment, so a loaded machine scales them alike (an A/B timing of
whole runs on a shared 2-core machine varies by more than the checks cost).

    python benchmarks/check_overhead.py                       # MPESpread-3 and Spread-4
    python benchmarks/check_overhead.py --steps 40000

Prints the figures and writes ``benchmarks/results/check_overhead.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import time
from collections.abc import Iterator

import torch as th
from _common import save_json  # noqa: E402  (the benchmarks folder)

import sb3_mattar.mattar.mattar as mattar_module
from sb3_mattar import MATTAR
from sb3_mattar.mattar.buffers import EpisodeBuffer

TASKS = ("mattar/MPESpread-3-v0", "mattar/Spread-4-v0")


@contextlib.contextmanager
def timed_checks(spent: dict[str, float]) -> Iterator[None]:
    """Accumulate the seconds spent in each training-time check into ``spent``."""
    saved = mattar_module.mask_values_ok, EpisodeBuffer._check_episode, MATTAR._check_update

    def wrap(name, fn):
        def timed(*args):
            start = time.perf_counter()
            try:
                return fn(*args)
            finally:
                spent[name] += time.perf_counter() - start

        return timed

    mattar_module.mask_values_ok = wrap("step_masks", saved[0])
    EpisodeBuffer._check_episode = wrap("episode", saved[1])
    MATTAR._check_update = wrap("update", saved[2])
    try:
        yield
    finally:
        mattar_module.mask_values_ok, EpisodeBuffer._check_episode, MATTAR._check_update = saved


def measure(task: str, steps: int, n_envs: int, train: bool) -> dict:
    kwargs = {"batch_size": 32} if train else {"buffer_size": 100_000, "batch_size": 100_000}
    model = MATTAR("PINPolicy", task, n_envs=n_envs, use_task_rep=False, seed=0, **kwargs)
    model.learn(40 * model.get_task(task).episode_limit)  # warm up (and fill past one batch)
    spent = {"step_masks": 0.0, "episode": 0.0, "update": 0.0}
    updates = model._n_updates
    with timed_checks(spent):
        start = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        total = time.perf_counter() - start
    checks = sum(spent.values())
    return {
        "task": task,
        "mode": "train" if train else "collect",
        "n_envs": n_envs,
        "env_steps": steps,
        "updates": model._n_updates - updates,
        "learn_seconds": round(total, 3),
        "check_seconds": {k: round(v, 5) for k, v in spent.items()},
        "overhead": round(checks / (total - checks), 5),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--steps", type=int, default=20_000, help="env steps of the timed learn() call")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "check_overhead.json"))
    args = parser.parse_args()
    th.set_num_threads(1)
    results = []
    for task in args.tasks:
        for train in (False, True):
            r = measure(task, args.steps, args.n_envs, train)
            results.append(r)
            print(
                f"{task:24s} {r['mode']:8s} {r['env_steps']} env steps, {r['updates']} updates in {r['learn_seconds']} s; "
                f"checks {sum(r['check_seconds'].values()):.4f} s = {100 * r['overhead']:.3f}% of the rest",
                flush=True,
            )
    payload = {
        "benchmark": "check_overhead",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
        "torch": th.__version__,
        "settings": {"steps": args.steps, "n_envs": args.n_envs, "torch_threads": 1},
        "results": results,
    }
    save_json(payload, args.out)


if __name__ == "__main__":
    main()
