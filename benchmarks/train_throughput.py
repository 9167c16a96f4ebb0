"""Training throughput of MATTAR: env-steps/s during ``learn()`` (updates included) and ms per update.

One gradient step on a batch of 32 episodes per collected episode (``gradient_steps=1``,
``batch_size=32``), GRU agent, on ``mattar/MPESpread-3-v0`` (our batched numpy simple_spread),
``mattar/MPE2Spread-3-v0`` (mpe2's own simple_spread, one Python env per copy: what the peers' figures
were measured on) and ``mattar/Spread-4-v0``.

    python benchmarks/train_throughput.py                # all three tasks, one torch thread
    python benchmarks/train_throughput.py --threads 1 2  # and two (slow when the machine is shared)
    python benchmarks/train_throughput.py --steps 20000 --threads 1
    python benchmarks/train_throughput.py --threads 1 --compare-with /tmp/base --rounds 3
    python benchmarks/train_throughput.py --tasks --source-sets spread gather   # only the four-source sets
    python benchmarks/train_throughput.py --tasks --source-sets spread --paper --steps 0 --compare-with /tmp/base --rounds 3
    python benchmarks/train_throughput.py --tasks --source-sets spread --paper --steps 0 --autocast-dtype bfloat16

The four-source sets (Spread and Gather 2/4/7/9, the paper's Tables 4 and 5) report ms per update on each
task's own batch (the default ``update_schedule="per_task"``), ms per summed update (``"summed"``: a batch of
every source), ms per acting step of ``n_envs`` teams (``T = 1``) and env-steps/s in ``learn()`` at 1 and 0.25
updates per episode (``--steps 0`` skips it). ``--paper`` uses the paper profile's settings of each family
(Spread: batches capped at 128 agent-episodes, gamma 0.95, lr 1e-3) instead of batches of 32 episodes.

``--compare-with DIR`` runs the same measurement on another copy of the package (``DIR`` holds its
``sb3_mattar/``, e.g. ``git archive HEAD~3 sb3_mattar | tar -x -C DIR``) in subprocesses that
alternate with this one, so a loaded machine slows both alike; the JSON then holds both figures
and their ratios. Phase 1 (representation learning) runs with a small budget during the warm-up:
it is not what this benchmark times.

Prints the figures and writes ``benchmarks/results/train_throughput.json``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import platform
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch as th
from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar import MATTAR

TASKS = ("mattar/MPESpread-3-v0", "mattar/MPE2Spread-3-v0", "mattar/Spread-4-v0")
# the paper's four-source sets (Tables 4 and 5): what a transfer benchmark run trains on
SOURCE_SETS = {
    "spread": [f"mattar/Spread-{n}-v0" for n in (2, 4, 7, 9)],
    "gather": [f"mattar/Gather-{n}-v0" for n in (2, 4, 7, 9)],
}


def _small_phase1(cls: type) -> dict:
    # the --compare-with baseline may predate phase1_kwargs (its flat names are repr_steps / repr_updates)
    if "phase1_kwargs" in inspect.signature(cls).parameters:
        return {"phase1_kwargs": {"steps": 1000, "updates": 20}}
    return {"repr_steps": 1000, "repr_updates": 20}


def measure(task: str, threads: int, steps: int, n_envs: int, n_updates: int, seed: int = 0) -> dict:
    th.set_num_threads(threads)  # for model.train() called directly; learn() uses the model's n_threads
    model = MATTAR(
        "PINPolicy",
        task,
        n_envs=n_envs,
        batch_size=32,
        gradient_steps=1.0,
        seed=seed,
        **_small_phase1(MATTAR),
        n_threads=threads,
    )
    # warm up: fill the buffer past one batch (training starts at 32 episodes), then time
    limit = model.get_task(task).episode_limit
    model.learn(40 * limit, reset_num_timesteps=True)
    start = time.perf_counter()
    model.train(n_updates)
    ms_per_update = (time.perf_counter() - start) / n_updates * 1000

    updates_before, steps_before = model._n_updates, model.num_timesteps
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    elapsed = time.perf_counter() - start
    n_steps = model.num_timesteps - steps_before
    n_updates_learn = model._n_updates - updates_before
    episodes = len(model.ep_info_buffer) and sum(ep["l"] for ep in model.ep_info_buffer) / len(model.ep_info_buffer)
    return {
        "task": task,
        "torch_threads": threads,
        "n_envs": n_envs,
        "env_steps_per_s": round(n_steps / elapsed, 1),
        "ms_per_update": round(ms_per_update, 2),
        "updates_during_learn": n_updates_learn,
        "env_steps_during_learn": n_steps,
        "updates_per_episode": round(n_updates_learn / max(1, n_steps / max(episodes, 1)), 3),
        "mean_episode_length": round(float(episodes), 1),
        "learn_seconds": round(elapsed, 2),
    }


def _paper_family_kwargs(family: str) -> dict:
    """The paper profile's settings of ``family`` (e.g. Spread's gamma, learning rate and batch cap), less its schedule."""
    from sb3_mattar.benchmark.profiles import PROFILES

    kwargs = PROFILES["paper"].family_kwargs.get(family, {})
    return {k: v for k, v in kwargs.items() if k in ("gamma", "learning_rate", "batch_agents")}


def measure_sources(
    family: str,
    threads: int,
    steps: int,
    n_envs: int,
    n_updates: int,
    seed: int = 0,
    paper: bool = False,
    autocast_dtype: str | None = None,
) -> dict:
    """The four-source workload: ms per update on each task's own batch (``update_schedule="per_task"``),
    ms per summed update (one batch of every source), ms per acting step of ``n_envs`` teams, and env-steps/s
    in ``learn()`` at 1 and 0.25 updates per episode (skipped when ``steps`` is 0). No phase 1
    (``use_task_rep=False``): it is not what this measures. ``paper``: the paper profile's settings of the
    family (Spread: batches capped at 128 agent-episodes), else batches of 32 episodes. ``autocast_dtype``: the
    policy's ``autocast_dtype`` (None: fp32)."""
    th.set_num_threads(threads)
    tasks = SOURCE_SETS[family]
    extra = _paper_family_kwargs(family) if paper else {}
    out: dict = {"family": family, "tasks": tasks, "torch_threads": threads, "n_envs": n_envs, "settings": extra}
    if autocast_dtype is not None:
        # only for this copy: a baseline may predate the option
        extra = {**extra, "policy_kwargs": {"autocast_dtype": autocast_dtype}}
        out["autocast_dtype"] = autocast_dtype
    # fill every buffer past one batch without updating (a vanishing replay ratio owes no update yet)
    model = MATTAR(
        "PINPolicy",
        tasks,
        use_task_rep=False,
        n_envs=n_envs,
        batch_size=32,
        buffer_size=200,
        gradient_steps=1e-6,
        seed=seed,
        n_threads=threads,
        **extra,
    )
    limit = max(model.get_task(t).episode_limit for t in tasks)
    model.learn(40 * len(tasks) * limit)
    batch_size = None if paper else 32
    per_task, cpu_per_task, acting = {}, {}, {}
    for task in tasks:
        model.train(1, batch_size=batch_size, task_ids=[task])
        start, cpu_start = time.perf_counter(), time.thread_time()
        model.train(n_updates, batch_size=batch_size, task_ids=[task])
        per_task[task] = round((time.perf_counter() - start) / n_updates * 1000, 1)
        # the thread's own CPU time: with one torch thread, what a shared machine's waits do not inflate
        cpu_per_task[task] = round((time.thread_time() - cpu_start) / n_updates * 1000, 1)
        acting[task] = _ms_per_act(model, task, n_envs)
    start = time.perf_counter()
    model.train(max(1, n_updates // 4), batch_size=batch_size)
    out["ms_per_update_per_task"] = per_task
    out["ms_per_update_mean_over_tasks"] = round(sum(per_task.values()) / len(per_task), 1)
    out["ms_per_summed_update"] = round((time.perf_counter() - start) / max(1, n_updates // 4) * 1000, 1)
    out["cpu_ms_per_update_per_task"] = cpu_per_task
    out["ms_per_act_per_task"] = acting
    for ratio in (1.0, 0.25) if steps else ():
        model.gradient_steps = ratio
        before_steps, before_updates = model.num_timesteps, model._n_updates
        start = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        elapsed = time.perf_counter() - start
        out[f"learn_gradient_steps_{ratio}"] = {
            "env_steps_per_s": round((model.num_timesteps - before_steps) / elapsed, 1),
            "updates": model._n_updates - before_updates,
            "seconds": round(elapsed, 1),
        }
    return out


def _ms_per_act(model: MATTAR, task: str, n_envs: int, calls: int = 200) -> float:
    """ms per acting step (``T = 1``) of ``n_envs`` teams of ``task`` on observations of its first step."""
    runner = model._runner(task)
    layout = runner.info.layout
    batch = runner.buffer.sample(n_envs, np.random.default_rng(0))
    obs, avail = batch.obs[:, 0].contiguous(), batch.avail[:, 0].contiguous()
    hidden = model.policy.agent_net.initial_state(n_envs * layout.n_agents)
    model.policy.act(obs, avail, layout, None, hidden)
    start = time.perf_counter()
    for _ in range(calls):
        model.policy.act(obs, avail, layout, None, hidden)
    return round((time.perf_counter() - start) / calls * 1000, 3)


def sources_elsewhere(package_dir: str, family: str, threads: int, args: argparse.Namespace) -> dict:
    """``measure_sources`` in a subprocess that imports ``sb3_mattar`` from ``package_dir``."""
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); sys.path.insert(1, sys.argv[2]); "
        "import train_throughput as tt; a = sys.argv[3:]; "
        "print(json.dumps(tt.measure_sources(a[0], *map(int, a[1:5]), paper=a[5] == '1')))"
    )
    n_updates = max(2, args.source_updates)
    return _json_elsewhere(code, package_dir, family, threads, args.steps, args.n_envs, n_updates, int(args.paper))


def measure_elsewhere(package_dir: str, task: str, threads: int, args: argparse.Namespace) -> dict:
    """``measure`` in a subprocess that imports ``sb3_mattar`` from ``package_dir``."""
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); sys.path.insert(1, sys.argv[2]); "
        "import train_throughput as tt; "
        "print(json.dumps(tt.measure(sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]), int(sys.argv[7]))))"
    )
    return _json_elsewhere(code, package_dir, task, threads, args.steps, args.n_envs, args.updates)


def _json_elsewhere(code: str, package_dir: str, *args: Any) -> dict:
    """The JSON that ``code`` prints last, run in a subprocess with ``package_dir`` and this folder on its path."""
    here = os.path.dirname(os.path.abspath(__file__))
    argv = [package_dir, here, *map(str, args)]
    out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _print(label: str, r: dict) -> None:
    print(
        f"{label:9s} {r['task']:24s} threads={r['torch_threads']} n_envs={r['n_envs']}: "
        f"{r['env_steps_per_s']:8.1f} env-steps/s in learn(), {r['ms_per_update']:6.2f} ms/update, "
        f"{r['updates_per_episode']} updates/episode",
        flush=True,
    )


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", default=list(TASKS))
    parser.add_argument(
        "--source-sets", nargs="*", default=list(SOURCE_SETS), help="four-source sets to measure (default: %(default)s)"
    )
    parser.add_argument("--threads", nargs="+", type=int, default=[1], help="torch thread counts to measure (e.g. 1 2)")
    parser.add_argument("--steps", type=int, default=10_000, help="env steps timed inside learn()")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--updates", type=int, default=50, help="updates timed alone for ms per update")
    parser.add_argument(
        "--source-updates",
        type=int,
        default=5,
        help="updates per task and round timed on the four-source sets (a summed update: a quarter as many); "
        "more give steadier figures on a shared machine",
    )
    parser.add_argument("--compare-with", default=None, help="folder holding another copy of sb3_mattar/ (the baseline)")
    parser.add_argument("--rounds", type=int, default=1, help="alternating rounds with --compare-with")
    parser.add_argument(
        "--paper", action="store_true", help="four-source sets at the paper profile's family settings (Spread: batch cap)"
    )
    parser.add_argument(
        "--autocast-dtype",
        default=None,
        choices=["bfloat16"],
        help="four-source sets: train this copy with PINPolicy(autocast_dtype=...) (the baseline stays fp32)",
    )
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "train_throughput.json"))
    return parser


def single_tasks(args: argparse.Namespace) -> tuple[list[dict], list[dict]]:
    """Every task at every thread count; with ``--compare-with`` alternating with the baseline, and the ratios."""
    results, comparisons = [], []
    for task in args.tasks:
        for threads in args.threads:
            for _ in range(args.rounds if args.compare_with else 1):
                base = measure_elsewhere(args.compare_with, task, threads, args) if args.compare_with else None
                if base is not None:
                    _print("baseline", base)
                r = measure(task, threads, args.steps, args.n_envs, args.updates)
                results.append(r)
                _print("this", r)
                if base is not None:
                    c = {
                        "task": task,
                        "torch_threads": threads,
                        "baseline": base,
                        "this": r,
                        "speedup_env_steps_per_s": round(r["env_steps_per_s"] / base["env_steps_per_s"], 3),
                        "speedup_update": round(base["ms_per_update"] / r["ms_per_update"], 3),
                        "load_avg": os.getloadavg() if hasattr(os, "getloadavg") else None,
                    }
                    comparisons.append(c)
                    print(f"          speedup: {c['speedup_env_steps_per_s']}x env-steps/s, {c['speedup_update']}x per update")
    return results, comparisons


def source_sets(args: argparse.Namespace) -> tuple[list[dict], list[dict]]:
    """The four-source sets: ms per per-task and per summed update, and learn()'s env steps per second; with
    ``--compare-with`` alternating with the baseline, and the ratios of the per-update times."""
    measured, comparisons = [], []
    for family in args.source_sets:
        for threads in args.threads:
            for _ in range(args.rounds if args.compare_with else 1):
                base = sources_elsewhere(args.compare_with, family, threads, args) if args.compare_with else None
                r = measure_sources(
                    family,
                    threads,
                    args.steps,
                    args.n_envs,
                    max(2, args.source_updates),
                    paper=args.paper,
                    autocast_dtype=args.autocast_dtype,
                )
                measured.append(r)
                if base is not None:
                    speedup = {
                        k: round(base["ms_per_update_per_task"][k] / v, 3) for k, v in r["ms_per_update_per_task"].items()
                    }
                    cpu = r["cpu_ms_per_update_per_task"]
                    cpu_speedup = {k: round(base["cpu_ms_per_update_per_task"][k] / v, 3) for k, v in cpu.items()}
                    act = {k: round(base["ms_per_act_per_task"][k] / v, 3) for k, v in r["ms_per_act_per_task"].items()}
                    comparisons.append(
                        {
                            "family": family,
                            "torch_threads": threads,
                            "baseline": base,
                            "this": r,
                            "speedup_update_per_task": speedup,
                            "speedup_update_cpu_time_per_task": cpu_speedup,
                            "speedup_act_per_task": act,
                            "load_avg": os.getloadavg() if hasattr(os, "getloadavg") else None,
                        }
                    )
                    print(f"baseline {family}: {base['ms_per_update_per_task']} ms per per-task update", flush=True)
                    print(f"          speedup per update: {speedup} (thread CPU time: {cpu_speedup}); per acting step: {act}")
                learned = (
                    f"; learn(): {r['learn_gradient_steps_1.0']['env_steps_per_s']} env-steps/s at 1 update/episode, "
                    f"{r['learn_gradient_steps_0.25']['env_steps_per_s']} at 0.25"
                    if args.steps
                    else ""
                )
                print(
                    f"{family} 2/4/7/9 threads={threads}: {r['ms_per_update_per_task']} ms per per-task update "
                    f"(mean {r['ms_per_update_mean_over_tasks']}), {r['ms_per_summed_update']} ms per summed update, "
                    f"{r['ms_per_act_per_task']} ms per acting step{learned}",
                    flush=True,
                )
    return measured, comparisons


def main() -> None:
    args = make_parser().parse_args()
    results, comparisons = single_tasks(args)
    sets, set_comparisons = source_sets(args)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    payload = {
        "benchmark": "train_throughput",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "load_avg": load},
        "torch": th.__version__,
        "settings": {"batch_size": 32, "gradient_steps_per_episode": 1.0, "agent": "GRU 64", "steps": args.steps},
        "results": results,
        "source_sets": sets,
    }
    if comparisons or set_comparisons:
        payload["baseline"] = args.compare_with
        payload["comparisons"] = comparisons
        payload["source_set_comparisons"] = set_comparisons
    payload["command"] = " ".join(["python benchmarks/train_throughput.py", *sys.argv[1:]])
    save_json(payload, args.out)


if __name__ == "__main__":
    main()
