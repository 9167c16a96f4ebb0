"""Learning speed: success on every source task against env steps *and* against wall-clock.

One run trains MATTAR (or "w/o task rep.") on a family's four source tasks (Spread or Gather 2/4/7/9)
and evaluates every source greedily every ``--eval-every`` env steps. A run is resumable: it saves a
checkpoint (model, optimizer, target networks, every task's buffer, counters, the curve so far) every
``--checkpoint-every`` seconds, atomically, and the same command continues from it after a kill.

    python benchmarks/learning_speed.py run --family spread --method mattar --seed 0
    python benchmarks/learning_speed.py run --family gather --method no_task_rep --seed 1 --steps 2000000
    python benchmarks/learning_speed.py run --family spread --set gradient_steps=0.25 --tag rr025
    python benchmarks/learning_speed.py run --family spread --sizes 2 4 --tag small   # a diagnostic: two sources
    python benchmarks/learning_speed.py run --family spread --compare-with 3db2e73   # the same run on that commit
    python benchmarks/learning_speed.py plot --family spread       # one PNG, both x-axes, every run found

A run writes ``benchmarks/results/learning_speed/<family>-<method>-<tag>-seed<k>.json`` (the spec, the
commit, the curve: steps, training wall-clock, success per source) and keeps its checkpoint in
``runs/learning_speed/<same name>/`` (not committed). ``--compare-with COMMIT`` checks that commit out
in a temporary git worktree and runs the same spec with its package, tagged with the commit.
Training wall-clock excludes the evaluations; the machine is shared, so compare runs made at the
same time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results", "learning_speed")
RUNS = os.path.join(REPO, "runs", "learning_speed")
FAMILIES = {
    "spread": [f"mattar/Spread-{n}-v0" for n in (2, 4, 7, 9)],
    "gather": [f"mattar/Gather-{n}-v0" for n in (2, 4, 7, 9)],
}
METHODS = {"mattar": {"use_task_rep": True}, "no_task_rep": {"use_task_rep": False}}
# The paper's Table 4 / 5 MATTAR row on the sources (for the plot's reference marks).
PAPER = {
    "spread": {"2": 1.00, "4": 0.97, "7": 0.17, "9": 0.12},
    "gather": {"2": 1.00, "4": 1.00, "7": 0.82, "9": 0.84},
}


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _write_json(path: str, payload: Any) -> None:
    """Write to a temporary name in the same folder, then rename: a kill never leaves half a file."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=1)
    os.replace(tmp, path)


def _commit(repo: str) -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", repo, *args], capture_output=True, text=True).stdout.strip()

    out, dirty = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    return out + ("+dirty" if dirty else "")


def run_name(args: argparse.Namespace) -> str:
    return f"{args.family}-{args.method}-{args.tag}-seed{args.seed}"


# -- checkpoints -------------------------------------------------------------------------------------
def save_checkpoint(model: Any, folder: str, state: dict[str, Any]) -> None:
    """MATTAR's own checkpoint (model, optimizer, targets, explainer, every task's buffer, running episodes,
    counters and RNG states, written atomically) with the run's state (spec, curve, wall-clock) inside."""
    model.save_checkpoint(os.path.join(folder, "checkpoint.zip"), extra=state)


def load_checkpoint(folder: str, sources: list[str]) -> tuple[Any, dict[str, Any]] | None:
    """The model and run state saved in ``folder``, or None when there is no checkpoint yet."""
    from sb3_mattar import MATTAR

    path = os.path.join(folder, "checkpoint.zip")
    if not os.path.exists(path):
        return None
    model = MATTAR.load_checkpoint(path, env=sources)
    return model, model.checkpoint_extra


# -- one run -----------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict[str, Any]:
    """One run (or its continuation from ``runs/learning_speed/<name>/``): phase 1, then training with
    an evaluation every ``eval_every`` steps; the JSON result is written at the end."""
    import torch as th

    th.set_num_threads(args.threads)
    sources = _sources(args)
    name = run_name(args)
    folder = os.path.join(args.runs, name)
    model, state = _start_or_resume(args, sources, folder, name)
    # the code each resumed part of the run used (a resumed run may pick up newer code)
    state["commits"].append(args.commit or _commit(REPO))
    if model.use_task_rep and not model.representation_ready:
        start = time.perf_counter()
        model.train_explainer()
        state["phase1_wall_s"] = time.perf_counter() - start
        print(f"phase 1: {state['phase1_wall_s']:.0f} s", flush=True)
        save_checkpoint(model, folder, state)

    def evaluate() -> dict[str, float]:
        seed = 100_000 + args.seed
        return {t.split("-")[1]: model.evaluate(t, n_episodes=args.eval_episodes, seed=seed)["success_rate"] for t in sources}

    curve = _curve_callback(model, state, args, evaluate, folder)
    remaining = args.steps - model.num_timesteps
    if remaining > 0 and curve.wall() < args.max_wall_s:
        model.learn(remaining, callback=curve, reset_num_timesteps=model.num_timesteps == 0)
    state["train_wall_s"] = curve.wall()
    if not state["curve"] or state["curve"][-1]["steps"] < model.num_timesteps:
        state["curve"].append(_point(model, state["train_wall_s"], evaluate()))
    save_checkpoint(model, folder, state)
    result = {
        "name": name,
        "commits": state["commits"],
        "spec": state["spec"],
        "sources": sources,
        "phase1_wall_s": state["phase1_wall_s"],
        "train_wall_s": round(state["train_wall_s"], 1),
        "resumes": state["resumes"],
        "num_timesteps": int(model.num_timesteps),
        "stopped_by_wall_clock": state["train_wall_s"] >= args.max_wall_s,
        "stopped_when_solved": _solved(state["curve"], args.stop_when_solved),
        "final_success": state["curve"][-1]["success"],
        "curve": state["curve"],
    }
    result_path = os.path.join(args.out, f"{name}.json")
    _write_json(result_path, result)
    print(f"saved {result_path}", flush=True)
    return result


def _sources(args: argparse.Namespace) -> list[str]:
    """The family's four sources, or the team sizes of ``--sizes`` (a diagnostic, e.g. without the large teams)."""
    if not args.sizes:
        return FAMILIES[args.family]
    return [f"mattar/{args.family.capitalize()}-{n}-v0" for n in args.sizes]


def _run_spec(args: argparse.Namespace) -> dict[str, Any]:
    overrides = {k: _parse_value(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    keys = ("family", "method", "seed", "steps", "eval_every", "eval_episodes", "max_wall_s", "threads")
    spec = {**{k: getattr(args, k) for k in keys[:-1]}, "overrides": overrides, "threads": args.threads}
    if args.sizes:  # absent otherwise, so that checkpoints written before the option still resume
        spec["sizes"] = list(args.sizes)
    return spec


def _start_or_resume(args: argparse.Namespace, sources: list[str], folder: str, name: str) -> tuple[Any, dict[str, Any]]:
    """A new model and run state, or the checkpointed ones (refused when the checkpoint holds another spec)."""
    from sb3_mattar import MATTAR

    spec = _run_spec(args)
    loaded = load_checkpoint(folder, sources)
    if loaded is None:
        kwargs = {**METHODS[args.method], **spec["overrides"]}
        model = MATTAR("PINPolicy", sources, seed=args.seed, verbose=0, n_threads=args.threads, **kwargs)
        return model, {"spec": spec, "curve": [], "train_wall_s": 0.0, "phase1_wall_s": None, "resumes": 0, "commits": []}
    model, state = loaded
    if state["spec"] != spec:
        raise SystemExit(f"{folder} holds a checkpoint of another spec:\n{state['spec']}\nvs\n{spec}")
    state["resumes"] += 1
    state.setdefault("commits", [])
    print(f"resumed {name} at {model.num_timesteps} steps ({state['train_wall_s']:.0f} s of training)", flush=True)
    return model, state


def _solved(curve: list[dict[str, Any]], level: float | None) -> bool:
    """Every source at ``level`` or more in the last two evaluations (``--stop-when-solved``)."""
    if level is None or len(curve) < 2:
        return False
    return all(min(point["success"].values()) >= level for point in curve[-2:])


def _point(model: Any, wall_s: float, success: dict[str, float]) -> dict[str, Any]:
    return {
        "steps": int(model.num_timesteps),
        "wall_s": round(wall_s, 1),
        "n_updates": int(model._n_updates),
        "success": success,
    }


def _curve_callback(model: Any, state: dict[str, Any], args: argparse.Namespace, evaluate: Any, folder: str) -> Any:
    """The callback that evaluates every ``eval_every`` steps and checkpoints every ``checkpoint_every``
    seconds of training (evaluation and checkpoint time are not training time)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.t0 = time.perf_counter()
            self.base = state["train_wall_s"]
            self.last_ckpt = time.perf_counter()
            points = state["curve"]
            self.next_eval = (points[-1]["steps"] + args.eval_every) if points else 0

        def wall(self) -> float:
            return self.base + time.perf_counter() - self.t0

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                pause = time.perf_counter()
                point = _point(model, self.wall(), evaluate())
                state["curve"].append(point)
                print(json.dumps(point), flush=True)
                self.t0 += time.perf_counter() - pause
                self.next_eval = self.num_timesteps + args.eval_every
            return self.wall() < args.max_wall_s and not _solved(state["curve"], args.stop_when_solved)

        def _on_rollout_start(self) -> None:
            # at a rollout start every counter describes finished work: a resumed run repeats the uninterrupted one
            if time.perf_counter() - self.last_ckpt >= args.checkpoint_every:
                pause = time.perf_counter()
                state["train_wall_s"] = self.wall()
                save_checkpoint(model, folder, state)
                self.last_ckpt = time.perf_counter()
                self.t0 += self.last_ckpt - pause

    return Curve()


def compare_with(args: argparse.Namespace, argv: list[str]) -> None:
    """Run this script's spec with the package of ``args.compare_with`` (a temporary git worktree)."""
    commit = subprocess.run(
        ["git", "-C", REPO, "rev-parse", "--short", args.compare_with], capture_output=True, text=True, check=True
    ).stdout.strip()
    tree = os.path.join(tempfile.gettempdir(), f"sb3_mattar_{commit}")
    if not os.path.exists(tree):
        subprocess.run(["git", "-C", REPO, "worktree", "add", "--detach", tree, commit], check=True)
    rest = [a for i, a in enumerate(argv) if a != "--compare-with" and (i == 0 or argv[i - 1] != "--compare-with")]
    tag = [f"--tag={args.tag}-{commit}", f"--commit={commit}", f"--out={args.out}", f"--runs={args.runs}"]
    env = {**os.environ, "PYTHONPATH": tree + os.pathsep + os.environ.get("PYTHONPATH", "")}
    subprocess.run([sys.executable, os.path.abspath(__file__), *rest, *tag], env=env, check=True)


# -- plot --------------------------------------------------------------------------------------------
def _tag(name: str, family: str, method: str) -> str:
    """The ``--tag`` of a run from its name ``<family>-<method>-<tag>-seed<k>``."""
    return name.removeprefix(f"{family}-{method}-").rsplit("-seed", 1)[0]


def _seed_mean(members: list[dict], task: str, key: str, scale: float) -> tuple[list[float], list[float]]:
    """Mean over seeds of each run's success as a step function of ``key`` (steps or seconds).

    The grid is every x at which some run was evaluated; a run counts with its latest evaluation at or
    before x, and keeps its last one after it ended (solved, stopped, or at the cap).
    """
    grid = sorted({p[key] for m in members for p in m["curve"]})
    y = []
    for x in grid:
        latest = [[p for p in m["curve"] if p[key] <= x] for m in members]
        y.append(sum(pts[-1]["success"][task] if pts else 0.0 for pts in latest) / len(members))
    return [x / scale for x in grid], y


def plot(args: argparse.Namespace) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for file in sorted(os.listdir(args.out)):
        if file.startswith(f"{args.family}-") and file.endswith(".json"):
            with open(os.path.join(args.out, file)) as f:
                runs.append(json.load(f))
    if not runs:
        raise SystemExit(f"no {args.family} runs in {args.out}")
    groups: dict[str, list[dict]] = {}
    for r in runs:
        tag = _tag(r["name"], args.family, r["spec"]["method"])
        if not args.tags or tag in args.tags:
            groups.setdefault(f"{r['spec']['method']} ({tag})", []).append(r)
    if not groups:
        raise SystemExit(f"no {args.family} runs tagged {args.tags} in {args.out}")
    tasks = list(PAPER[args.family])
    colors = dict(zip(tasks, plt.get_cmap("tab10").colors, strict=False))
    styles = ["-", "--", ":", "-."]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True)
    for style, (label, members) in zip(styles * 4, groups.items(), strict=False):
        for task in [t for t in tasks if all(t in m["curve"][0]["success"] for m in members)]:
            for ax, key, scale in ((axes[0], "steps", 1e6), (axes[1], "wall_s", 60.0)):
                x, y = _seed_mean(members, task, key, scale)
                ax.plot(x, y, style, color=colors[task], label=f"{task} agents, {label}, {len(members)} seed(s)")
    for task in tasks:
        for ax in axes:
            ax.axhline(PAPER[args.family][task], color=colors[task], lw=0.6, alpha=0.5)
    axes[0].set_xlabel("env steps (millions, all sources together)")
    axes[1].set_xlabel("training wall-clock (minutes, evaluations excluded)")
    axes[0].set_ylabel("greedy evaluation success rate")
    for ax in axes:
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.suptitle(
        f"{args.family.capitalize()} sources: success against steps and wall-clock "
        "(thin lines: the paper's MATTAR at 2M steps; a run that ended early keeps its last value)"
    )
    fig.tight_layout()
    path = os.path.join(args.out, f"{args.family}.png")
    fig.savefig(path, dpi=110)
    print(f"saved {path}")
    return path


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train one method on a family's sources (resumable)")
    r.add_argument("--family", choices=sorted(FAMILIES), default="spread")
    r.add_argument("--method", choices=sorted(METHODS), default="mattar")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--sizes", type=int, nargs="+", default=None, help="team sizes to train on (default: 2 4 7 9)")
    r.add_argument("--steps", type=int, default=2_000_000, help="env steps over all sources (default: %(default)s)")
    r.add_argument("--max-wall-s", type=float, default=90 * 60, help="training wall-clock cap (default: %(default)s)")
    r.add_argument(
        "--stop-when-solved",
        type=float,
        default=None,
        metavar="LEVEL",
        help="stop once every source has succeeded at >= LEVEL in two evaluations in a row (frees the core)",
    )
    r.add_argument("--eval-every", type=int, default=100_000, help="env steps between evaluations (default: %(default)s)")
    r.add_argument("--eval-episodes", type=int, default=32, help="episodes per source per evaluation (default: %(default)s)")
    r.add_argument("--checkpoint-every", type=float, default=600, help="seconds between checkpoints (default: %(default)s)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a MATTAR constructor override")
    r.add_argument("--tag", default="default", help="names the configuration in file names (default: %(default)s)")
    r.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    r.add_argument("--compare-with", default=None, metavar="COMMIT", help="run the same spec on another commit")
    r.add_argument("--commit", default=None, help=argparse.SUPPRESS)
    r.add_argument("--out", default=RESULTS, help="results folder (default: %(default)s)")
    r.add_argument("--runs", default=RUNS, help="checkpoint folder (default: %(default)s)")
    p = sub.add_parser("plot", help="one PNG per family from every run's JSON")
    p.add_argument("--family", choices=sorted(FAMILIES), default="spread")
    p.add_argument("--out", default=RESULTS)
    p.add_argument("--tags", nargs="+", default=None, help="plot only the runs with these tags (default: all)")
    args = parser.parse_args(argv)
    if args.command == "plot":
        plot(args)
    elif args.compare_with:
        compare_with(args, argv)
    else:
        run(args)


if __name__ == "__main__":
    main()
