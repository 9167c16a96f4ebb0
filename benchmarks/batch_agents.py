"""ms per update on each Spread source, with every task's batch at ``batch_size`` and with ``batch_agents``.

    python benchmarks/batch_agents.py [--batch-agents 128 64] [--updates 8]

Fills the four Spread sources' buffers with epsilon-greedy episodes (no updates), then times
``train(updates, task_ids=[task])`` for each task and setting, in one process (ratios are what to
compare: the machine is shared). Writes ``benchmarks/results/batch_agents.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition

TASKS = [f"mattar/Spread-{n}-v0" for n in (2, 4, 7, 9)]
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "batch_agents.json")


def ms_per_update(model: MultiTaskValueDecomposition, task_id: str, updates: int) -> float:
    """Mean ms of one update on ``task_id``'s batch, after two warm-up updates."""
    model.train(2, task_ids=[task_id])
    start = time.perf_counter()
    model.train(updates, task_ids=[task_id])
    return (time.perf_counter() - start) / updates * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-agents", type=int, nargs="+", default=[128, 64])
    parser.add_argument("--updates", type=int, default=8)
    args = parser.parse_args()
    # gradient_steps must be > 0; this small a ratio fills the buffers without an update
    model = MultiTaskValueDecomposition("PINPolicy", TASKS, gradient_steps=1e-9, buffer_size=300, seed=0)
    model.learn(4 * 8 * 60 * 12)
    rows = {}
    for setting in [None, *args.batch_agents]:
        model.batch_agents = setting
        row = {t.split("/")[-1]: round(ms_per_update(model, t, args.updates)) for t in TASKS}
        episodes = {t.split("/")[-1]: model.task_batch_size(t) for t in TASKS}
        mean = sum(row.values()) / len(row)
        rows[str(setting)] = {"ms_per_update": row, "episodes": episodes, "mean_ms": round(mean)}
        print(f"batch_agents={setting}: ms {row}, episodes {episodes}, mean {mean:.0f} ms", flush=True)
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump({"batch_size": model.batch_size, "rows": rows, "load": os.getloadavg()[0]}, f, indent=1)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
