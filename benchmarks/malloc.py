"""How much of a policy update is spent in the allocator: glibc's defaults against sb3_mattar's setting.

An update on Spread-9 (32 episodes of 70 steps, 9 agents) creates tensors of tens of MB. With
glibc's defaults each one above the (dynamic) mmap threshold is a fresh ``mmap``, whose pages fault
in on first touch, and freed memory is trimmed back to the OS; sb3_mattar's ``tune_malloc`` keeps
such blocks in the heap for reuse (``mallopt``: mmap threshold 1 GiB, top pad 512 MiB, trim
threshold 1 GiB). The arithmetic is the same, so the parameters after the updates must be equal.

Each setting runs in its own process (the allocator is per process), alternating, ``--rounds`` times:

    python benchmarks/malloc.py --tasks mattar/Spread-4-v0 mattar/Spread-9-v0 --rounds 3

Output: median ms per update of each setting, their ratio, the peak resident memory, and whether the
parameters matched; saved to ``benchmarks/results/malloc.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def child(task: str, updates: int, tuned: bool) -> dict:
    """One process: fill a buffer, then time ``updates`` single updates; ms, checksum, peak RSS."""
    os.environ["SB3_MATTAR_MALLOPT"] = "1" if tuned else "0"
    import torch as th

    from sb3_mattar import MATTAR

    model = MATTAR("PINPolicy", task, use_task_rep=False, n_envs=8, batch_size=32, buffer_size=64, seed=0)
    model.learn(40 * model.get_task(task).episode_limit)
    th.set_num_threads(1)
    model.train(2)  # warm up
    times = []
    for _ in range(updates):
        start = time.perf_counter()
        model.train(1)
        times.append(time.perf_counter() - start)
    params = th.nn.utils.parameters_to_vector(model.policy.parameters()).double()
    return {
        "ms_per_update": round(1000 * statistics.median(times), 1),
        "checksum": float(params.sum()),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["mattar/Spread-4-v0", "mattar/Spread-9-v0"])
    parser.add_argument("--updates", type=int, default=8, help="updates timed per process")
    parser.add_argument("--rounds", type=int, default=3, help="alternating processes per setting")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "malloc.json"))
    parser.add_argument("--child", nargs=3, metavar=("TASK", "UPDATES", "TUNED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]), args.child[2] == "1")))
        return
    results = {}
    for task in args.tasks:
        runs: dict[str, list[dict]] = {"glibc defaults": [], "tune_malloc": []}
        for _ in range(args.rounds):
            for name, tuned in (("glibc defaults", "0"), ("tune_malloc", "1")):
                cmd = [sys.executable, __file__, "--child", task, str(args.updates), tuned]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
                runs[name].append(json.loads(out))
        base, tuned = (statistics.median(r["ms_per_update"] for r in runs[k]) for k in runs)
        same = len({r["checksum"] for k in runs for r in runs[k]}) == 1
        results[task] = {
            "ms_per_update_median": {"glibc defaults": base, "tune_malloc": tuned},
            "speedup": round(base / tuned, 2),
            "peak_rss_mb_max": {k: max(r["peak_rss_mb"] for r in v) for k, v in runs.items()},
            "same_parameters": same,
            "runs": runs,
        }
        print(
            f"{task}: {base:.0f} ms -> {tuned:.0f} ms per update ({base / tuned:.2f}x), same parameters: {same}, "
            f"peak RSS {results[task]['peak_rss_mb_max']}",
            flush=True,
        )
    load = os.getloadavg()
    payload = {"benchmark": "malloc", "rounds": args.rounds, "updates": args.updates, "load_avg": load, "results": results}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(payload, f, indent=1)
    print(f"saved {args.out} (load average {load[0]:.1f})")


if __name__ == "__main__":
    main()
