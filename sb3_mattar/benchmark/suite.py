"""The two benchmarks end to end: resolve the configuration, run the grid, write tables, plots, JSON.

Outputs of ``transfer`` in ``out``:

- ``config.json``: the resolved configuration (written first; ``report`` rebuilds from it);
- ``runs/<method>_seed<k>/result.json`` and ``model.zip``: one per run (resumable);
- ``report.md``: the paper's Table 1/3/4/5 layout (ours / paper), mean return, training wall-clock and
  collection throughput, Table 6 (mu) and the per-source errors;
- ``learning_curves_<task>.png``: success vs env steps per source task, seeds shaded;
- ``results.json``: configuration, package versions, git commit, wall time, summary and every raw
  figure of every run.

``finetune`` writes the same kinds of files: ``finetune_report.md``, ``finetune_<task>.png``,
``finetune_results.json``.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from typing import Any

from sb3_mattar.benchmark.finetune_runs import finetune_run
from sb3_mattar.benchmark.paper import PAPER_BUDGET, PAPER_CASE_STUDY, PAPER_SOURCES, PAPER_TRANSFER, PAPER_WEIGHTS
from sb3_mattar.benchmark.plots import plot_curves
from sb3_mattar.benchmark.profiles import FINETUNE_VARIANTS, get_family, get_method, get_preset, get_profile, task_label
from sb3_mattar.benchmark.runner import RunFn, run_grid
from sb3_mattar.benchmark.runs import methods_to_train, transfer_run
from sb3_mattar.benchmark.spec import RunSpec, git_commit, load_finished, package_versions, run_dir, write_json
from sb3_mattar.benchmark.tables import (
    budget_text,
    format_mean_std,
    mean_std,
    options_line,
    summarise_transfer,
    transfer_report,
)

CONFIG_FILE = "config.json"


def resolve_config(
    family: str,
    profile: str,
    sources: Sequence[str] | None = None,
    unseen: Sequence[str] | None = None,
    seeds: int | None = None,
    timesteps: int | None = None,
    timesteps_per_task: int | None = None,
    adapt_steps: int | None = None,
    eval_episodes: int | None = None,
    curve_every: int | None = None,
    finetune_steps: int | None = None,
    methods: Sequence[str] | None = None,
    model_kwargs: dict[str, Any] | None = None,
    command: str | None = None,
    stop_when_solved: float | None = None,
    max_train_s: float | None = None,
    preset: str | None = None,
) -> dict[str, Any]:
    """The full configuration of a benchmark: the profile's values, overridden by every given argument.

    :param family: task family (``spread``, ``gather``, ``navigation``, ``smax-marines``, ``smax-sz``).
    :param profile: ``tiny``, ``quick`` or ``paper``.
    :param sources: source task names or ids (default: the family's, cut to the profile's ``max_sources``).
    :param unseen: unseen task names or ids (default: the family's, cut to ``max_unseen``).
    :param seeds: number of seeds.
    :param timesteps: training steps per run, all sources together. Given alone, it replaces the profile's
        budget (a profile's budget per task included).
    :param timesteps_per_task: env steps of each source task per run (a task stops there while the others go on).
        Given alone, it replaces the profile's budget: no cap in all.
    :param adapt_steps: steps to infer an unseen task's representation.
    :param eval_episodes: evaluation episodes per task.
    :param curve_every: env steps between learning-curve points.
    :param finetune_steps: steps of each fine-tuning / from-scratch run.
    :param methods: table rows (method keys or the paper's labels).
    :param model_kwargs: MATTAR constructor options, on top of the profile's (and its ones for ``family``).
    :param command: the command line, recorded in the outputs.
    :param stop_when_solved: end a run's training once every source reaches this success rate in two
        learning-curve points in a row (None: the full ``timesteps``).
    :param max_train_s: end a run's training once its policy has trained this many seconds (None: no cap).
    :param preset: a learner of :data:`~sb3_mattar.benchmark.profiles.PRESETS` (``"authors"``), over the profile's
        and the family's settings, under ``model_kwargs``.
    """
    fam, prof = get_family(family), get_profile(profile)
    sources = list(sources) if sources else list(fam.sources[: prof.max_sources])
    unseen = list(unseen) if unseen else list(fam.unseen[: prof.max_unseen])
    methods = [get_method(m).key for m in (methods or prof.methods)]
    if timesteps is None and timesteps_per_task is None:
        timesteps, timesteps_per_task = prof.timesteps, prof.timesteps_per_task
    config = {
        "family": fam.name,
        "profile": prof.name,
        "profile_note": prof.note,
        "sources": [fam.env_id(s) for s in sources],
        "unseen": [fam.env_id(u) for u in unseen],
        "seeds": prof.seeds if seeds is None else seeds,
        "timesteps": timesteps,
        "timesteps_per_task": timesteps_per_task,
        "adapt_steps": prof.adapt_steps if adapt_steps is None else adapt_steps,
        "eval_episodes": prof.eval_episodes if eval_episodes is None else eval_episodes,
        "curve_every": prof.curve_every if curve_every is None else curve_every,
        "curve_episodes": prof.curve_episodes,
        "finetune_steps": prof.finetune_steps if finetune_steps is None else finetune_steps,
        "methods": methods,
        "model_kwargs": {
            **prof.model_kwargs,
            **prof.family_kwargs.get(fam.name, {}),
            **(get_preset(preset) if preset else {}),
            **(model_kwargs or {}),
        },
        "command": command or shlex.join(["python", "-m", "sb3_mattar.benchmark", *sys.argv[1:]]),
    }
    if preset is not None:
        config["preset"] = preset
    if stop_when_solved is not None:
        config["stop_when_solved"] = stop_when_solved
    if max_train_s is not None:
        config["max_train_s"] = max_train_s
    for key in ("seeds", "timesteps", "adapt_steps", "eval_episodes", "curve_every", "finetune_steps"):
        if key == "timesteps" and config[key] is None:
            continue  # a budget per task alone
        if not isinstance(config[key], int) or config[key] < 0:
            raise ValueError(f"{key} must be a non-negative int, got {config[key]!r} ({type(config[key]).__name__})")
    per_task = config["timesteps_per_task"]
    if per_task is not None and (not isinstance(per_task, int) or isinstance(per_task, bool) or per_task < 1):
        raise ValueError(f"timesteps_per_task must be an int >= 1, got {per_task!r} ({type(per_task).__name__})")
    if config["seeds"] < 1:
        raise ValueError(f"seeds must be >= 1, got {config['seeds']}")
    overlap = set(config["sources"]) & set(config["unseen"])
    if overlap:
        raise ValueError(f"tasks {sorted(overlap)} are both source and unseen tasks")
    exploration = prof.exploration_steps(config["timesteps"], len(config["sources"]), per_task)
    if exploration is not None and "exploration_steps" not in config["model_kwargs"]:
        config["model_kwargs"]["exploration_steps"] = exploration
    return config


def _spec(config: dict[str, Any], kind: str, method: str, seed: int, **extra: Any) -> RunSpec:
    fields = (
        "sources",
        "unseen",
        "timesteps",
        "adapt_steps",
        "eval_episodes",
        "curve_every",
        "curve_episodes",
        "finetune_steps",
    )
    values = {k: config[k] for k in fields}
    # a config without the key has a budget in all only
    values["timesteps_per_task"] = config.get("timesteps_per_task")
    values["model_kwargs"] = dict(config["model_kwargs"])
    if kind == "transfer":
        values["stop_when_solved"] = config.get("stop_when_solved")
        values["max_train_s"] = config.get("max_train_s")
    values.update(extra)
    return RunSpec(kind=kind, family=config["family"], method=method, seed=seed, **values)


def transfer_specs(config: dict[str, Any]) -> list[RunSpec]:
    """The grid of a transfer benchmark: every method that must be trained, for every seed."""
    return [_spec(config, "transfer", m, seed) for m in methods_to_train(config["methods"]) for seed in range(config["seeds"])]


def _header(config: dict[str, Any], wall_time_s: float | None) -> dict[str, Any]:
    return {"config": config, "versions": package_versions(), "git_commit": git_commit(), "wall_time_s": wall_time_s}


def write_transfer_report(
    out_dir: str, results: Sequence[dict[str, Any]], config: dict[str, Any], wall_time_s: float | None
) -> dict[str, Any]:
    """Write ``report.md``, ``learning_curves_<task>.png`` and ``results.json`` from the run results.

    :return: the contents of ``results.json``.
    """
    summary = {k: v for k, v in summarise_transfer(results).items() if k in config["methods"]}
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(transfer_report(summary, config) + network_warning(results))
    plots = []
    for task in config["sources"]:
        curves: dict[str, list[dict[str, Any]]] = {}
        for result in results:
            curves.setdefault(get_method(result["spec"]["method"]).label, []).append(result["figures"]["curve"])
        path = plot_curves(curves, task, os.path.join(out_dir, f"learning_curves_{task_label(task)}.png"))
        if path:
            plots.append(os.path.basename(path))
    data = {
        **_header(config, wall_time_s),
        "summary": summary,
        "plots": plots,
        "paper": {
            "transfer": PAPER_TRANSFER.get(config["family"]),
            "source": PAPER_SOURCES.get(config["family"]),
            "weights": PAPER_WEIGHTS.get(config["family"]),
            "case_study": PAPER_CASE_STUDY,
            "budget": PAPER_BUDGET,
        },
        "runs": list(results),
    }
    write_json(os.path.join(out_dir, "results.json"), data)
    return data


def network_warning(results: Sequence[dict[str, Any]]) -> str:
    """A report section when the runs trained different networks (z aside: it is the methods' difference), else ``""``."""
    by_network: dict[str, list[str]] = {}
    for result in results:
        network = dict(result["figures"].get("network") or {})
        if not network:
            continue  # a result written before runs recorded their network
        spec = result["spec"]
        by_network.setdefault(json.dumps(network, sort_keys=True), []).append(f"{spec['method']} seed {spec['seed']}")
    if len(by_network) < 2:
        return ""
    lines = ["", "## Warning: the runs trained different networks", ""]
    lines += [f"- {', '.join(runs)}: `{network}`" for network, runs in by_network.items()]
    return "\n".join(lines) + "\n"


def transfer_benchmark(
    out_dir: str,
    config: dict[str, Any],
    n_jobs: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    force: bool = False,
    progress: bool = True,
    run_fn: RunFn = transfer_run,
) -> dict[str, Any]:
    """Run (or resume) a transfer benchmark and write its report.

    :param out_dir: output folder.
    :param config: from :func:`resolve_config`.
    :param n_jobs: parallel runs (local backend).
    :param backend: ``"local"`` or ``"ray"``.
    :param ray_address: Ray cluster address (None: a local Ray).
    :param force: rerun finished runs.
    :param progress: progress bar over the grid.
    :param run_fn: what one run does (tests inject a fake one).
    :return: the contents of ``results.json``.
    """
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, CONFIG_FILE), config)
    start = time.perf_counter()
    results = run_grid(transfer_specs(config), out_dir, run_fn, n_jobs, backend, ray_address, force, progress)
    return write_transfer_report(out_dir, results, config, time.perf_counter() - start)


def rebuild_report(out_dir: str) -> dict[str, Any]:
    """Rebuild the report of ``out_dir`` from its ``config.json`` and finished runs (no training).

    :raises FileNotFoundError: if ``out_dir`` holds no benchmark or none of its runs finished.
    """
    path = os.path.join(out_dir, CONFIG_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: {out_dir!r} is not a benchmark output folder")
    with open(path) as f:
        config = json.load(f)
    if config.get("kind") == "finetune":
        first = _finished(out_dir, finetune_specs(config))
        z_by_seed = _z_by_seed(first)
        results = first + (_finished(out_dir, finetune_specs(config, z_by_seed)) if z_by_seed else [])
        writer = write_finetune_report
    else:
        results, writer = _finished(out_dir, transfer_specs(config)), write_transfer_report
    if not results:
        raise FileNotFoundError(f"no finished run in {out_dir!r}: run the benchmark first")
    return writer(out_dir, results, config, None)


def _finished(out_dir: str, specs: Sequence[RunSpec]) -> list[dict[str, Any]]:
    loaded = [load_finished(run_dir(out_dir, s), s) for s in specs]
    return [r for r in loaded if r is not None]


# -- fine-tuning (paper Section 4.2, Figure 4) ---------------------------------------------------


def finetune_specs(config: dict[str, Any], z_by_seed: dict[int, list[float]] | None = None) -> list[RunSpec]:
    """Stage 1 (``finetune``, ``scratch_no_rep``) or, given the fine-tuned z per seed, stage 2 (``scratch_rep``)."""
    init = config.get("init_from")
    if z_by_seed is None:
        specs = []
        # the exploration option is the fine-tuned policy's alone: the from-scratch runs start at epsilon 1 either way
        eps = config.get("finetune_eps")
        for seed in range(config["seeds"]):
            init_from = os.path.join(init, "runs", f"mattar_seed{seed}") if init else None
            specs.append(_spec(config, "finetune", "finetune", seed, init_from=init_from, finetune_eps=eps))
            specs.append(_spec(config, "finetune", "scratch_no_rep", seed))
        return specs
    return [
        _spec(config, "finetune", "scratch_rep", seed, model_kwargs={**config["model_kwargs"], "task_z": z})
        for seed, z in sorted(z_by_seed.items())
    ]


def _finetune_table(by_variant: dict[str, list[dict[str, Any]]]) -> tuple[list[str], dict[str, Any]]:
    """The report's table (success and mean return, zero-shot and final) and its summary."""
    lines = [
        "| | zero-shot success | final success | zero-shot return | final return |",
        "| --- | --- | --- | --- | --- |",
    ]
    summary = {}
    for key, label in FINETUNE_VARIANTS.items():
        runs = by_variant.get(key, [])
        if not runs:
            continue
        zero_shots = [r["figures"]["zero_shot"] for r in runs if r["figures"]["zero_shot"]]
        finals = [r["figures"]["final"] for r in runs]
        row = {
            "zero_shot": mean_std([z["success_rate"] for z in zero_shots]),
            "final": mean_std([f["success_rate"] for f in finals]),
            "zero_shot_return": mean_std([z["mean_return"] for z in zero_shots]),
            "final_return": mean_std([f["mean_return"] for f in finals]),
        }
        summary[key] = {"label": label, **row}
        cells = [format_mean_std(v["mean"], v["std"]) for v in row.values()]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines, summary


def _exploration_line(config: dict[str, Any]) -> str:
    eps = config.get("finetune_eps")
    if eps is None:
        return "Exploration: every variant starts at the model's initial epsilon on the target, as on a new task."
    return (
        f"Exploration: MATTAR fine-tuning starts at epsilon {eps:g} on the target (`--finetune-eps`); learning from"
        " scratch at the model's initial epsilon."
    )


def write_finetune_report(
    out_dir: str, results: Sequence[dict[str, Any]], config: dict[str, Any], wall_time_s: float | None
) -> dict[str, Any]:
    """Write ``finetune_report.md``, ``finetune_<task>.png`` (success), ``finetune_<task>_return.png``
    and ``finetune_results.json``."""
    target = config["unseen"][0]
    by_variant: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        by_variant.setdefault(result["spec"]["method"], []).append(result)
    table, summary = _finetune_table(by_variant)
    lines = [
        f"# Fine-tuning on {target} (paper Section 4.2, Figure 4)",
        "",
        f"Command: `{config['command']}`",
        "",
        f"Profile {config['profile']}: {config['profile_note']}",
        f"Budget: {config['seeds']} seed(s), {config['finetune_steps']} steps per curve"
        + (
            f", MATTAR trained on the sources first ({budget_text(config['timesteps'], config.get('timesteps_per_task'))})."
            if not config.get("init_from")
            else "."
        ),
        options_line(config),
        _exploration_line(config),
        "",
        "Paper: fine-tuning the transferred policy learns faster and ends higher than learning from scratch"
        " (with or without z).",
        "",
        *table,
    ]
    with open(os.path.join(out_dir, "finetune_report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    curves = {FINETUNE_VARIANTS[k]: [r["figures"]["curve"] for r in v] for k, v in by_variant.items()}
    name, title = f"finetune_{task_label(target)}", f"fine-tuning on {target.split('/')[-1]}"
    paths = [
        plot_curves(curves, target, os.path.join(out_dir, f"{name}.png"), title=title),
        plot_curves(curves, target, os.path.join(out_dir, f"{name}_return.png"), title=title, metric="return"),
    ]
    data = {
        **_header(config, wall_time_s),
        "summary": summary,
        "plots": [os.path.basename(p) for p in paths if p],
        "runs": list(results),
    }
    write_json(os.path.join(out_dir, "finetune_results.json"), data)
    return data


def finetune_benchmark(
    out_dir: str,
    config: dict[str, Any],
    n_jobs: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    force: bool = False,
    progress: bool = True,
    run_fn: RunFn = finetune_run,
) -> dict[str, Any]:
    """Run (or resume) the fine-tuning comparison on ``config["unseen"][0]`` and write its report.

    Two stages: fine-tuning and learning from scratch without z, then learning from scratch with
    the z that each seed's fine-tuning run inferred (the paper feeds "the same task representation").
    ``config["init_from"]``, a transfer benchmark folder, reuses its trained MATTAR models. Where other
    processes hold some of stage 1's runs (the same command in another shell), this one goes on with the
    stage-2 runs whose z is ready before it waits for theirs.
    """
    config = {**config, "kind": "finetune"}
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, CONFIG_FILE), config)
    start = time.perf_counter()
    grid = {"run_fn": run_fn, "n_jobs": n_jobs, "backend": backend, "ray_address": ray_address, "progress": progress}
    stage1 = finetune_specs(config)
    if not force:  # (force reruns every run: one pass per stage, or a second pass would only load them)
        done = run_grid(stage1, out_dir, wait_for_held=False, **grid)
        if _z_by_seed(done):
            run_grid(finetune_specs(config, _z_by_seed(done)), out_dir, wait_for_held=False, **grid)
    first = run_grid(stage1, out_dir, force=force, **grid)
    second = run_grid(finetune_specs(config, _z_by_seed(first)), out_dir, force=force, **grid)
    return write_finetune_report(out_dir, first + second, config, time.perf_counter() - start)


def _z_by_seed(results: list[dict[str, Any]]) -> dict[int, list[float]]:
    """The z each seed's finished fine-tuning run inferred (what its learning from scratch w/ repr. is fed)."""
    return {r["spec"]["seed"]: r["figures"]["task_rep"]["z"] for r in results if r["spec"]["method"] == "finetune"}
