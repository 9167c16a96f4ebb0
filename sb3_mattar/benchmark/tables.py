"""Aggregate run results over seeds and write them as the paper's tables (Markdown) and JSON.

Everything here reads only the stored run results, so a report can be rebuilt at any time
(``python -m sb3_mattar.benchmark report --out DIR``) and is the same whatever backend ran it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_mattar.benchmark.paper import PAPER_CASE_STUDY, PAPER_SOURCES, PAPER_WEIGHTS, paper_cell
from sb3_mattar.benchmark.profiles import METHODS, get_method, paper_key, task_label

MISSING = "n/a"


def mean_std(values: Sequence[float]) -> dict[str, Any]:
    """Mean and (population) standard deviation over seeds, with the raw values."""
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    return {"mean": float(array.mean()), "std": float(array.std()), "n": int(array.size), "values": array.tolist()}


def _rows(results: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Table row key -> the runs that evaluated it (a ``mattar`` run also evaluates ``zero_task_rep``)."""
    grouped: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        for key in result["figures"]["eval"]:
            grouped.setdefault(key, []).append(result)
    # The paper's row order, then anything else.
    order = [key for key in METHODS if key in grouped] + sorted(set(grouped) - set(METHODS))
    return {key: grouped[key] for key in order}


def summarise_transfer(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per table row: success / return / length on every task and mu / source errors per unseen task.

    :param results: stored transfer results (see :func:`sb3_mattar.benchmark.runner.execute`).
    :return: ``{row_key: {"label", "seeds", "success_rate": {task: mean_std}, "mean_return": ...,
        "mean_length": ..., "weights": {unseen: {source: mean_std}}, "source_errors": ...}}``;
        weights are given for the row of the model that inferred them.
    """
    summary: dict[str, Any] = {}
    for key, runs in _rows(results).items():
        entry: dict[str, Any] = {"label": get_method(key).label if key in METHODS else key}
        entry["seeds"] = sorted(run["spec"]["seed"] for run in runs)
        tasks = list(runs[0]["spec"]["sources"]) + list(runs[0]["spec"]["unseen"])
        for metric in ("success_rate", "mean_return", "mean_length"):
            entry[metric] = {t: mean_std([run["figures"]["eval"][key][t][metric] for run in runs]) for t in tasks}
        own = [run for run in runs if run["spec"]["method"] == key]
        # the training of each run of this row's own model (the 0 task rep. row has none)
        entry["training"] = [
            {
                "seed": run["spec"]["seed"],
                "steps": run["figures"].get("num_timesteps"),
                "train_s": run["figures"].get("timing_s", {}).get("train"),
                "throughput": run["figures"].get("throughput"),
                # None for a result without the counts per task
                "task_timesteps": run["figures"].get("task_timesteps"),
                "task_updates": run["figures"].get("task_updates"),
            }
            for run in sorted(own, key=lambda run: run["spec"]["seed"])
        ]
        for field in ("weights", "source_errors"):
            entry[field] = {}
            for unseen in runs[0]["spec"]["unseen"]:
                reps = [run["figures"]["task_reps"][unseen] for run in own if unseen in run["figures"].get("task_reps", {})]
                if reps and reps[0].get(field):
                    sources = list(reps[0][field])
                    entry[field][unseen] = {s: mean_std([rep[field][s] for rep in reps]) for s in sources}
        if key == "mattar":
            entry["objectives"] = summarise_objectives(own)
        summary[key] = entry
    return summary


def summarise_objectives(runs: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The paper's mu objective beside the model's own, over the runs that measured both (None: none did).

    :return: ``{"own_lambda_loc", "success_rate": {unseen: mean_std}, "paper_success_rate": ...,
        "paper_weights": {unseen: {source: mean_std}}, "seeds"}``; both success rates come from the same runs.
    """
    runs = [run for run in runs if run["figures"].get("objectives")]
    if not runs:
        return None
    unseen = list(runs[0]["figures"]["objectives"]["paper"]["eval"])
    paper = [run["figures"]["objectives"]["paper"] for run in runs]
    sources = list(paper[0]["task_reps"][unseen[0]]["weights"]) if unseen else []
    return {
        "own_lambda_loc": runs[0]["figures"]["objectives"]["own"]["transfer_kwargs"]["lambda_loc"],
        "seeds": sorted(run["spec"]["seed"] for run in runs),
        "success_rate": {u: mean_std([run["figures"]["eval"]["mattar"][u]["success_rate"] for run in runs]) for u in unseen},
        "paper_success_rate": {u: mean_std([p["eval"][u]["success_rate"] for p in paper]) for u in unseen},
        "paper_weights": {u: {s: mean_std([p["task_reps"][u]["weights"][s] for p in paper]) for s in sources} for u in unseen},
    }


def objectives_lines(objectives: dict[str, Any], sources: Sequence[str]) -> list[str]:
    """The report section comparing mu's objectives: zero-shot success, then the paper objective's mu."""
    unseen = list(objectives["success_rate"])
    own = f"MATTAR, with locality (lambda_loc = {objectives['own_lambda_loc']:g})"
    lines = [_row([""] + [task_label(u) for u in unseen]), _row(["---"] * (len(unseen) + 1))]
    for label, key in ((own, "success_rate"), ("MATTAR, the paper's objective (lambda_loc = 0)", "paper_success_rate")):
        cells = [format_mean_std(objectives[key][u]["mean"], objectives[key][u]["std"]) for u in unseen]
        lines.append(_row([label, *cells]))
    return [
        f"Same trained models, same adaptation samples and evaluation episodes (seeds {objectives['seeds']}); "
        "only mu's objective differs.",
        "",
        *lines,
        "",
        "mu under the paper's objective:",
        "",
        weights_table(objectives["paper_weights"], sources),
    ]


def format_mean_std(mean: float | None, std: float | None, spec: str = ".2f") -> str:
    """``"mean ± std"`` of a table cell, or ``n/a`` when there is no value."""
    return MISSING if mean is None else f"{mean:{spec}} ± {std:{spec}}"


def transfer_table(summary: dict[str, Any], family: str, sources: Sequence[str], unseen: Sequence[str]) -> str:
    """The paper's Table 1/3/4/5 layout: rows are methods, columns source then unseen tasks.

    Each cell reads ``ours / paper`` (mean ± std over seeds); ``n/a`` where there is no figure.
    """
    tasks = list(sources) + list(unseen)
    header = ["", "Source tasks"] + [""] * (len(sources) - 1) + ["Unseen tasks"] + [""] * (len(unseen) - 1)
    lines = [_row(header), _row(["---"] * len(header)), _row([""] + [task_label(t) for t in tasks])]
    for entry in summary.values():
        cells = [entry["label"]]
        for task in tasks:
            ours = entry["success_rate"].get(task, {})
            paper = paper_cell(family, entry["label"], paper_key(task))
            theirs = format_mean_std(*paper) if paper else MISSING
            cells.append(f"{format_mean_std(ours.get('mean'), ours.get('std'))} / {theirs}")
        lines.append(_row(cells))
    return "\n".join(lines)


def training_table(summary: dict[str, Any]) -> str:
    """Env steps and training wall-clock of every trained run (rows: methods, one cell per seed)."""
    trained = [entry for entry in summary.values() if entry.get("training")]
    if not trained:
        return MISSING
    seeds = sorted({run["seed"] for entry in trained for run in entry["training"]})
    lines = [_row([""] + [f"seed {seed}" for seed in seeds]), _row(["---"] * (len(seeds) + 1))]
    for entry in trained:
        by_seed = {run["seed"]: run for run in entry["training"]}
        cells = [entry["label"]]
        for seed in seeds:
            run = by_seed.get(seed)
            if run is None or run["steps"] is None:
                cells.append(MISSING)
            else:
                wall = f", {run['train_s'] / 60:.0f} min" if run["train_s"] is not None else ""
                cells.append(f"{run['steps'] / 1e6:.2f}M steps{wall}")
        lines.append(_row(cells))
    return "\n".join(lines)


def task_budget_table(summary: dict[str, Any], sources: Sequence[str]) -> str:
    """Each trained run's env steps and gradient updates on each source task (rows: runs, columns: sources).

    A cell reads ``<steps> (<updates> updates)``: the updates its task's batches took part in.
    """
    runs = [(entry["label"], run) for entry in summary.values() for run in entry.get("training", [])]
    runs = [(label, run) for label, run in runs if run.get("task_timesteps")]
    if not runs:
        return MISSING
    lines = [_row(["", "seed", *(task_label(s) for s in sources)]), _row(["---"] * (len(sources) + 2))]
    for label, run in runs:
        steps, updates = run["task_timesteps"], run.get("task_updates") or {}
        cells = [_steps_updates(steps.get(task), updates.get(task)) for task in sources]
        lines.append(_row([label, str(run["seed"]), *cells]))
    return "\n".join(lines)


def _steps_updates(steps: int | None, updates: int | None) -> str:
    if steps is None:
        return MISSING
    return f"{steps:,}" + ("" if updates is None else f" ({updates:,} updates)")


def collection_table(summary: dict[str, Any]) -> str:
    """Collection throughput of every trained run: env steps per second while collecting, and the VecEnv.

    A cell reads ``<steady> env steps/s collecting (<all>), <train> per training second``: ``steady`` leaves
    out each task's first rollout (e.g. JAX compiling the SMAX step), ``all`` keeps it, and the training
    rate counts phase 1 and the updates too.
    """
    runs = [(entry["label"], run) for entry in summary.values() for run in entry.get("training", [])]
    runs = [(label, run) for label, run in runs if run.get("throughput")]
    if not runs:
        return MISSING
    lines = [_row(["", "seed", "VecEnv (n_envs)", "env steps/s"]), _row(["---"] * 4)]
    for label, run in runs:
        t = run["throughput"]
        vec_envs = ", ".join(sorted(set(t["vec_env"].values())))
        rates = (t["collect_steady"]["env_steps_per_s"], t["collect"]["env_steps_per_s"], t["train_env_steps_per_s"])
        text = MISSING if rates[1] is None else f"{rates[0] or rates[1]:,.0f} collecting ({rates[1]:,.0f})"
        if rates[2] is not None:
            text += f", {rates[2]:,.0f} per training second"
        lines.append(_row([label, str(run["seed"]), f"{vec_envs} ({t['n_envs']})", text]))
    return "\n".join(lines)


def metric_table(summary: dict[str, Any], metric: str, tasks: Sequence[str]) -> str:
    """Ours only: one metric (``mean_return`` or ``mean_length``) per method and task."""
    lines = [_row([""] + [task_label(t) for t in tasks]), _row(["---"] * (len(tasks) + 1))]
    for entry in summary.values():
        cells = [entry["label"]] + [format_mean_std(entry[metric][t]["mean"], entry[metric][t]["std"]) for t in tasks]
        lines.append(_row(cells))
    return "\n".join(lines)


def weights_table(
    per_unseen: dict[str, dict[str, dict[str, Any]]],
    sources: Sequence[str],
    spec: str = ".2f",
    paper: dict[str, dict[str, float]] | None = None,
) -> str:
    """The paper's Table 6 layout: rows are source tasks, columns unseen tasks, cells mean ± std.

    :param spec: format of each number (``".3g"`` for prediction errors).
    :param paper: the paper's coefficients, unseen label -> source label -> mu (:data:`PAPER_WEIGHTS`);
        a column the paper has reads ``ours / paper``.
    """
    unseen = list(per_unseen)
    paper = paper or {}
    lines = [_row(["Source"] + [task_label(u) for u in unseen]), _row(["---"] * (len(unseen) + 1))]
    for source in sources:
        cells = [task_label(source)]
        for u in unseen:
            cell = per_unseen[u].get(source, {})
            text = format_mean_std(cell.get("mean"), cell.get("std"), spec)
            theirs = paper.get(task_label(u), {}).get(task_label(source))
            cells.append(text if theirs is None else f"{text} / {theirs:.2f}")
        lines.append(_row(cells))
    return "\n".join(lines)


def paper_weights_for(family: str, sources: Sequence[str]) -> dict[str, dict[str, float]] | None:
    """The paper's Table 6 columns of ``family`` when the run has the paper's very sources, else None.

    A coefficient is a share among the sources, so it compares only over the same set of sources.
    """
    weights = PAPER_WEIGHTS.get(family, {})
    ours = {task_label(s) for s in sources}
    same = {unseen: mu for unseen, mu in weights.items() if set(mu) == ours}
    return same or None


def paper_weights_lines(family: str) -> list[str]:
    """The paper's Table 6 coefficients of ``family`` as a reference (empty for a family without them)."""
    weights = PAPER_WEIGHTS.get(family)
    if not weights:
        return []
    columns = "; ".join(
        f"{unseen}: " + ", ".join(f"{source} {mu:.2f}" for source, mu in per_source.items())
        for unseen, per_source in weights.items()
    )
    return [
        f"Paper (Table 6, StarCraft II, over its {len(next(iter(weights.values())))} sources): {columns}. With the "
        "paper's sources a column the paper has reads `ours / paper` above. The paper's figures come from SMAC, "
        "not SMAX, so it is which sources mu favours that compares, not the numbers.",
    ]


def case_study_lines(per_unseen_weights: dict[str, Any], per_unseen_errors: dict[str, Any]) -> list[str]:
    """For each unseen task: our two largest weights and two lowest errors, beside the paper's expectation."""
    lines = [f"Paper (Section 3, Figure 3a): {PAPER_CASE_STUDY['expectation']}.", ""]
    for unseen, weights in per_unseen_weights.items():
        top = sorted(weights.items(), key=lambda kv: -kv[1]["mean"])[:2]
        errors = per_unseen_errors.get(unseen, {})
        low = sorted(errors.items(), key=lambda kv: kv[1]["mean"])[:2]
        top_text = ", ".join(f"{task_label(s)} ({v['mean']:.2f})" for s, v in top)
        low_text = ", ".join(f"{task_label(s)} ({v['mean']:.3g})" for s, v in low) or MISSING
        nearest = ", ".join(task_label(s) for s in nearest_goals(unseen, list(weights))[:2]) or MISSING
        lines.append(
            f"- {task_label(unseen)}: nearest source goals {nearest}; largest mu on {top_text}; "
            f"lowest prediction error on {low_text}"
        )
    return lines


def nearest_goals(task: str, sources: Sequence[str]) -> list[str]:
    """Source tasks ordered by the distance of their goal cell to ``task``'s (tasks with a ``goal``)."""
    from sb3_mattar.envs import TASKS

    def goal(t: str) -> np.ndarray | None:
        cell = TASKS.get(t, (None, {}))[1].get("goal")
        return None if cell is None else np.asarray(cell, dtype=np.float64)

    target = goal(task)
    with_goal = [s for s in sources if goal(s) is not None]
    if target is None:
        return []
    return sorted(with_goal, key=lambda s: float(np.linalg.norm(goal(s) - target)))


def budget_text(timesteps: int | None, timesteps_per_task: int | None) -> str:
    """A training budget in words: env steps per source task, in all, or both."""
    if timesteps_per_task is None:
        return f"{timesteps:,} training steps in all"
    if timesteps is None:
        return f"{timesteps_per_task:,} env steps per source task"
    return f"{timesteps_per_task:,} env steps per source task and at most {timesteps:,} in all"


def budget_line(config: dict[str, Any]) -> str:
    """The report's sentence on the budget of the training on the sources (and how the tasks share it)."""
    timesteps, per_task = config["timesteps"], config.get("timesteps_per_task")
    text = f"Training budget: {budget_text(timesteps, per_task)} per run"
    if per_task is None:
        return text + " (`--timesteps`): the sources take turns, a rollout each, until their steps together reach it."
    return (
        text + " (`--timesteps-per-task`" + ("" if timesteps is None else " and `--timesteps`") + "): each source "
        "task stops once its own steps reach its budget, the rollout that reaches it finishing its episodes, while "
        "the others go on, as in the authors' multi-task loop."
    )


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def options_line(config: dict[str, Any]) -> str:
    """The MATTAR options every run was built with on top of the library's defaults (the profile's and
    ``--model-kwargs``): the profile's note describes the profile, not what the command line overrode."""
    options = json.dumps(config.get("model_kwargs") or {}, sort_keys=True)
    return f"MATTAR options on top of the library defaults (profile and `--model-kwargs`): `{options}`."


def transfer_report(summary: dict[str, Any], config: dict[str, Any]) -> str:
    """The whole Markdown report of a transfer benchmark."""
    family, sources, unseen = config["family"], config["sources"], config["unseen"]
    parts = [
        f"# Transfer benchmark: {family}",
        "",
        f"Command: `{config['command']}`",
        "",
        f"Profile {config['profile']}: {config['profile_note']}",
        f"Budget: {config['seeds']} seed(s), {budget_text(config['timesteps'], config.get('timesteps_per_task'))} per "
        f"run, {config['adapt_steps']} adaptation steps per unseen task, {config['eval_episodes']} evaluation episodes "
        "per task.",
        budget_line(config),
        options_line(config),
        "",
        "## Zero-shot success rate (ours / paper, mean ± std over seeds)",
        "",
        f"Paper figures: {PAPER_SOURCES.get(family, 'none (the paper has no table for this family)')}.",
        "",
        transfer_table(summary, family, sources, unseen),
        "",
        "`0 task rep.` is the trained MATTAR model of the same seed fed z = 0 on every task (paper Section 4.1); "
        "`w/o task rep.` is a policy trained without z, explainer or phase 1.",
        "",
        "## Mean return (ours)",
        "",
        metric_table(summary, "mean_return", list(sources) + list(unseen)),
        "",
        "## Training (env steps and wall-clock per run, evaluations excluded)",
        "",
        training_table(summary),
        "",
        "## Env steps and updates per source task",
        "",
        task_budget_table(summary, sources),
        "",
        "## Collection throughput (env steps per second; VecEnv and copies per task)",
        "",
        collection_table(summary),
    ]
    if config.get("stop_when_solved") is not None:
        parts += [
            "",
            f"A run's training ended early once every source had a success rate >= {config['stop_when_solved']} "
            "at two learning-curve points in a row (`--stop-when-solved`).",
        ]
    if config.get("max_train_s") is not None:
        parts += [
            "",
            f"A run's training ended at {config['max_train_s'] / 60:.0f} minutes of policy training if it had not "
            "ended before (`--max-train-minutes`; phase 1 and evaluations not counted), so its steps depend on the "
            "machine's load: the training table gives each run's.",
        ]
    for key, entry in summary.items():
        parts += _representation_sections(key, entry, family, sources)
    return "\n".join(parts) + "\n"


def _representation_sections(key: str, entry: dict[str, Any], family: str, sources: Sequence[str]) -> list[str]:
    """A row's mu (Table 6), forward-model errors, objective comparison and case study (empty without mu)."""
    if not entry["weights"]:
        return []
    mattar = key == "mattar"
    parts = [
        "",
        f"## Learned mu per unseen task ({entry['label']}; the paper's Table 6)",
        "",
        weights_table(entry["weights"], sources, paper=paper_weights_for(family, sources) if mattar else None),
        "",
        *([*paper_weights_lines(family), ""] if mattar and family in PAPER_WEIGHTS else []),
        f"## Forward-model error per source task under the unseen task's z ({entry['label']}; Figure 3a)",
        "",
        weights_table(entry["source_errors"], sources, ".3g") if entry["source_errors"] else MISSING,
    ]
    if entry.get("objectives"):
        parts += [
            "",
            "## Zero-shot success on the unseen tasks: mu's objective with and without the locality term",
            "",
            *objectives_lines(entry["objectives"], sources),
        ]
    if family == "navigation" and mattar:
        parts += ["", "## Case study", "", *case_study_lines(entry["weights"], entry["source_errors"])]
    return parts
