"""Command line: ``python -m sb3_mattar.benchmark {transfer,finetune,report,status} ...``.

Examples::

    python -m sb3_mattar.benchmark transfer --family spread --sources 2 4 7 9 --unseen 3 5 6 8 \\
        --seeds 5 --timesteps 2e6 --out results/spread
    python -m sb3_mattar.benchmark transfer --family gather --profile quick --n-jobs 2 --out results/gather
    python -m sb3_mattar.benchmark transfer --family navigation --profile quick --out results/navigation
    python -m sb3_mattar.benchmark transfer --family smax-marines --profile tiny --out results/smax_tiny
    python -m sb3_mattar.benchmark finetune --family spread --target 6 --init-from results/spread --out results/spread_ft
    python -m sb3_mattar.benchmark report --out results/spread
    python -m sb3_mattar.benchmark status --out results/spread
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from collections.abc import Sequence
from typing import Any

from sb3_mattar.benchmark.profiles import FAMILIES, METHODS, PRESETS, PROFILES
from sb3_mattar.benchmark.tables import budget_text


def steps(text: str) -> int:
    """A step count written as an int or in float notation (``2e6``), e.g. for ``--timesteps``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of steps such as 50000 or 2e6, got {text!r}") from None
    if value < 0 or value != int(value):
        raise argparse.ArgumentTypeError(f"expected a non-negative whole number of steps, got {text!r}")
    return int(value)


def epsilon(text: str) -> float | None:
    """An epsilon in [0, 1], or ``initial`` (None: the model's initial epsilon), for ``--finetune-eps``."""
    if text == "initial":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an epsilon in [0, 1] or 'initial', got {text!r}") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"expected an epsilon in [0, 1] or 'initial', got {text!r}")
    return value


def json_dict(text: str) -> dict:
    """A JSON object, e.g. ``--model-kwargs '{"n_envs": 4}'``."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r} ({error})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {type(value).__name__}: {text!r}")
    return value


def profiles_help() -> str:
    """The profiles and task families, for ``--help``."""
    lines = ["profiles (--profile; an explicit flag overrides its profile's value):"]
    for p in PROFILES.values():
        lines.append(
            f"  {p.name:<7s} {p.seeds} seed(s), {budget_text(p.timesteps, p.timesteps_per_task)}, "
            f"{p.adapt_steps:,} adaptation steps, {p.eval_episodes} evaluation episodes"
        )
        if p.model_kwargs:
            lines.append("          MATTAR overrides: " + ", ".join(f"{k}={v}" for k, v in p.model_kwargs.items()))
        if p.exploration_fraction is not None:
            lines.append(f"          exploration_steps: {p.exploration_fraction} of each source task's own steps")
        lines.append(f"          {p.note}")
    lines.append("")
    lines.append("families (--family; --sources / --unseen take sizes or names as below, or full ids):")
    for f in FAMILIES.values():
        lines.append(f"  {f.name:<13s} {f.id_format}  sources {' '.join(f.sources)}  unseen {' '.join(f.unseen)}")
    lines.append("  (smax-* need the smax extra: pip install -e '.[smax]')")
    return "\n".join(lines)


JAX_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"


def jax_cache_dir(family: str) -> str | None:
    """Give JAX a persistent compilation cache for the SMAX families; the folder used (None: none).

    Compiling a SMAX map's jitted step takes 10-20 s per map and batch size on a CPU, in every process
    that runs it (each worker of ``--n-jobs``, each resumed run); from the cache it takes well under a
    second. ``$JAX_COMPILATION_CACHE_DIR`` chooses the folder (empty: no cache); by default it is
    ``$XDG_CACHE_HOME/sb3_mattar/jax`` (``~/.cache/sb3_mattar/jax``). It is set as an environment
    variable before JAX is imported, so worker processes inherit it.
    """
    if JAX_CACHE_ENV in os.environ or not family.startswith("smax"):
        return os.environ.get(JAX_CACHE_ENV) or None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    os.environ[JAX_CACHE_ENV] = path = os.path.join(base, "sb3_mattar", "jax")
    return path


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--family", choices=sorted(FAMILIES), default="spread", help="task family (see below)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="paper", help="budget (see below)")
    parser.add_argument(
        "--sources", nargs="+", help="source tasks: sizes (2 4 7 9), names or full gymnasium ids (default: the family's)"
    )
    parser.add_argument("--seeds", type=int, help="number of seeds, seeds 0..N-1 (default: the profile's)")
    parser.add_argument(
        "--timesteps",
        type=steps,
        help="training env steps on the sources per run, all sources together, e.g. 2e6; given without "
        "--timesteps-per-task it is the whole budget (default: the profile's)",
    )
    parser.add_argument(
        "--timesteps-per-task",
        type=steps,
        help="env steps of each source task per run, e.g. 2e6 (the authors' budget): a task stops there while the "
        "others go on; given without --timesteps there is no cap in all (default: the profile's)",
    )
    parser.add_argument(
        "--adapt-steps", type=steps, help="steps to infer an unseen task's representation (default: the profile's)"
    )
    parser.add_argument("--eval-episodes", type=int, help="evaluation episodes per task (default: the profile's)")
    parser.add_argument(
        "--curve-every", type=steps, help="env steps between learning-curve points, 0: none (default: the profile's)"
    )
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="a learner as others ran it, over the profile's settings: 'authors' is the authors' pymarl learner and "
        "multi-task loop (RMSprop 5e-4, 1-step targets, gamma 0.99, 32 episodes per batch, a shuffled task order, "
        "12 episodes and 12 updates per task per round, the limit step stored as terminal)",
    )
    parser.add_argument("--model-kwargs", type=json_dict, help="extra MATTAR constructor options as JSON (over --preset)")
    parser.add_argument(
        "--out",
        required=True,
        help="output folder (reruns resume from it; several processes given the same command share its runs)",
    )
    parser.add_argument("--n-jobs", type=int, default=1, help="parallel runs on this machine (processes)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="run locally or as Ray tasks")
    parser.add_argument("--ray-address", help="Ray cluster address (default: start a local Ray)")
    parser.add_argument("--force", action="store_true", help="rerun runs that already finished")
    parser.add_argument(
        "--checkpoint-every",
        type=float,
        default=600.0,
        metavar="SECONDS",
        help="seconds between a run's training checkpoints; the same command continues a killed run from its last one",
    )
    parser.add_argument(
        "--warm-start-every",
        type=float,
        default=3600.0,
        metavar="SECONDS",
        help="seconds between a run's warm starts: warm_start.zip, a checkpoint without buffers (a few MB, small enough "
        "to commit); a run whose checkpoint.zip is gone (a new machine) goes on from it, its buffers refilled",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Each option's default in its help (unless the help says it), and the epilog's lines as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or action.required:
            return text
        return f"{text} (default: %(default)s)"


def _finetune_parser(sub: Any, details: dict[str, Any]) -> None:
    """The ``finetune`` command's options."""
    finetune = sub.add_parser(
        "finetune",
        help="fine-tune the transferred policy vs learning from scratch",
        description="Fine-tune the transferred MATTAR policy on one unseen task against learning from scratch "
        "(with and without a task representation), the paper's Figure 4.",
        **details,
    )
    _common(finetune)
    finetune.add_argument("--target", help="the unseen task to fine-tune on (default: the family's first unseen task)")
    finetune.add_argument("--finetune-steps", type=steps, help="steps of each fine-tuning / from-scratch run")
    finetune.add_argument("--init-from", help="a transfer benchmark folder whose trained MATTAR models are reused")
    finetune.add_argument(
        "--finetune-eps",
        type=epsilon,
        default=0.05,
        help="epsilon at which the fine-tuned policy starts exploring the target, then decays as the model's "
        "schedule (default: 0.05, the final epsilon, as the authors' code, which keeps the loaded model's step "
        "counter; 'initial': the model's initial epsilon, as for a task new to it, which runs of version "
        "0.1.0a0 before this default did)",
    )


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_mattar.benchmark",
        description="The paper's experiments: transfer (Tables 1, 3-6: zero-shot transfer of MATTAR and its ablations, mu), "
        "finetune (Figure 4), figure (Figure 4 from several fine-tuning grids), report (rebuild an output folder's "
        "tables), status. `transfer --help` shows each option's default.",
        epilog=profiles_help(),
        formatter_class=_HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    details = {"epilog": profiles_help(), "formatter_class": _HelpFormatter}
    transfer = sub.add_parser(
        "transfer",
        help="train MATTAR and its ablations, transfer, write the paper's tables",
        description="Train MATTAR and its two ablations on the source tasks, transfer to each unseen task, "
        "and write report.md (the paper's table layout, ours / paper), mu, per-source errors, learning curves and "
        "results.json into --out.",
        **details,
    )
    _common(transfer)
    transfer.add_argument("--unseen", nargs="+", help="unseen tasks: sizes, names or full ids (default: the family's)")
    transfer.add_argument("--methods", nargs="+", choices=sorted(METHODS), help="table rows (default: all three)")
    transfer.add_argument(
        "--stop-when-solved",
        type=float,
        metavar="LEVEL",
        help="end a run's training once every source's success is >= LEVEL at two learning-curve points in a row "
        "(default: train the full --timesteps)",
    )
    transfer.add_argument(
        "--max-train-minutes",
        type=float,
        metavar="MIN",
        help="end a run's training on the sources once its policy has trained MIN minutes of wall-clock (phase 1 "
        "and evaluations left out, resumed runs added up): a budget at or under --timesteps that fits the time you have "
        "(default: no cap)",
    )
    _finetune_parser(sub, details)
    report = sub.add_parser("report", help="rebuild the tables, plots and JSON of an output folder")
    report.add_argument("--out", required=True, help="output folder of a transfer or finetune benchmark")
    status = sub.add_parser(
        "status",
        help="where each run of an output folder stands (finished, training: steps, clock, last save, last curve point)",
        description="Read an output folder's small files (never a model or a buffer) and print one line per run: "
        "its state, steps, policy-training clock against the cap, resumes, the age of its last checkpoint and its "
        "last learning-curve point. Safe while the grid runs.",
    )
    status.add_argument("--out", required=True, help="output folder of a transfer or finetune benchmark")
    status.add_argument("--json", action="store_true", help="print the status as JSON")
    figure = sub.add_parser(
        "figure",
        help="the paper's Figure 4: fine-tuning curves of several targets, one panel per grid, in one PNG",
        description="One panel per fine-tuning grid folder (GRID_A+GRID_B joins the grids of one target, e.g. two "
        "--finetune-eps): MATTAR fine-tuning and learning from scratch with and without z, mean over seeds, shaded "
        "between the worst and best seed. Prints each variant's mean at the first and last curve point.",
    )
    figure.add_argument("folders", nargs="+", help="fine-tuning grid folders (or their committed *_result.json copies)")
    figure.add_argument("--out", required=True, help="PNG file to write")
    figure.add_argument("--metric", choices=("success", "return"), default="success")
    figure.add_argument("--titles", nargs="+", help="one title per folder (default: each grid's target)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    parser = make_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["python", "-m", "sb3_mattar.benchmark", *argv])
    try:
        return _run(args)
    except (FileNotFoundError, ValueError) as error:  # bad input: a message, not a traceback
        parser.exit(2, f"{parser.prog} {args.command}: error: {error}\n")


def _run(args: argparse.Namespace) -> int:
    from sb3_mattar.benchmark.runs import CHECKPOINT_ENV, WARM_START_ENV
    from sb3_mattar.benchmark.suite import finetune_benchmark, rebuild_report, resolve_config, transfer_benchmark

    if args.command == "status":
        from sb3_mattar.benchmark.status import format_status, grid_status

        status = grid_status(args.out)
        print(json.dumps(status, indent=1) if args.json else format_status(status))
        return 0
    if args.command == "figure":
        from sb3_mattar.benchmark.plots import finetune_figure

        finetune_figure(args.folders, args.out, args.metric, args.titles)
        return 0
    if args.command == "report":
        rebuild_report(args.out)
        print(f"report rebuilt in {args.out}")
        return 0
    common = {
        "family": args.family,
        "profile": args.profile,
        "sources": args.sources,
        "seeds": args.seeds,
        "timesteps": args.timesteps,
        "timesteps_per_task": args.timesteps_per_task,
        "adapt_steps": args.adapt_steps,
        "eval_episodes": args.eval_episodes,
        "curve_every": args.curve_every,
        "model_kwargs": args.model_kwargs,
        "preset": args.preset,
        "command": args.command_line,
    }
    if not args.checkpoint_every > 0:
        raise ValueError(f"--checkpoint-every must be > 0 seconds, got {args.checkpoint_every}")
    # an environment variable, so that every worker process (local or Ray) sees it
    os.environ[CHECKPOINT_ENV] = repr(args.checkpoint_every)
    if not args.warm_start_every > 0:
        raise ValueError(f"--warm-start-every must be > 0 seconds, got {args.warm_start_every}")
    os.environ[WARM_START_ENV] = repr(args.warm_start_every)
    run = {"n_jobs": args.n_jobs, "backend": args.backend, "ray_address": args.ray_address, "force": args.force}
    run["progress"] = not args.no_progress
    cache = jax_cache_dir(args.family)
    if cache:
        print(f"JAX compilation cache: {cache} (${JAX_CACHE_ENV} sets it, empty for none)")
    if args.command == "transfer":
        if args.max_train_minutes is not None and not args.max_train_minutes > 0:
            raise ValueError(f"--max-train-minutes must be > 0, got {args.max_train_minutes}")
        cap_s = None if args.max_train_minutes is None else 60.0 * args.max_train_minutes
        config = resolve_config(
            **common, unseen=args.unseen, methods=args.methods, stop_when_solved=args.stop_when_solved, max_train_s=cap_s
        )
        transfer_benchmark(args.out, config, **run)
        report_file = os.path.join(args.out, "report.md")
    else:
        config = resolve_config(**common, unseen=[args.target] if args.target else None, finetune_steps=args.finetune_steps)
        config["unseen"] = config["unseen"][:1]
        config["init_from"] = args.init_from
        if args.finetune_eps is not None:
            config["finetune_eps"] = args.finetune_eps
        finetune_benchmark(args.out, config, **run)
        report_file = os.path.join(args.out, "finetune_report.md")
    with open(report_file) as f:
        print(f.read())
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
