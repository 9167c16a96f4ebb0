"""Where a benchmark grid stands, read from its folder alone: ``python -m sb3_mattar.benchmark status --out DIR``.

A grid at the paper's budget runs for hours and across restarts; this answers "which runs are done,
where is the running one, when did it last save, how is it learning" without loading a model. It
reads only small files: ``config.json``, each run's ``result.json`` / ``trained.json`` /
``progress.json`` and the JSON member of its training checkpoint (never the buffers).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from typing import Any

from sb3_mattar.benchmark.claims import claim_holder
from sb3_mattar.benchmark.runs import CHECKPOINT_FILE, PROGRESS_FILE, TRAINED_FILE
from sb3_mattar.benchmark.spec import RESULT_FILE, RunSpec, run_dir
from sb3_mattar.benchmark.suite import CONFIG_FILE, finetune_specs, transfer_specs

# a run's states, in the order a run goes through them
STATES = ("not started", "started", "training", "adapting", "finished")


def _read_json(path: str) -> dict[str, Any] | None:
    try:
        with open(path) as f:
            data = json.load(f)
    except (FileNotFoundError, json.JSONDecodeError):
        return None  # absent, or torn by a crash (the run writes it again)
    return data if isinstance(data, dict) else None


def _age_s(path: str, now: float) -> float | None:
    return now - os.path.getmtime(path) if os.path.exists(path) else None


def _last_point(curve: dict[str, Any] | None) -> dict[str, Any] | None:
    """The last learning-curve point: its step and each task's success rate."""
    if not curve or not curve.get("steps"):
        return None
    return {"steps": curve["steps"][-1], "success": {task: values[-1] for task, values in curve["success"].items()}}


def _checkpoint_state(path: str, spec: RunSpec) -> dict[str, Any]:
    from sb3_mattar.mattar.checkpoint import CheckpointError, read_checkpoint_extra

    try:
        extra = read_checkpoint_extra(path) or {}
    except (CheckpointError, OSError) as error:
        return {"checkpoint_error": str(error)}
    if extra.get("spec") != spec.to_dict():
        return {"checkpoint_error": "the checkpoint is of another spec (the next run sets it aside)"}
    return {
        "policy_train_s": extra.get("policy_train_s"),
        "resumes": extra.get("resumes"),
        "last_point": _last_point(extra.get("curve")),
    }


def run_status(spec: RunSpec, folder: str, now: float | None = None) -> dict[str, Any]:
    """The state of one run from the files in its ``folder``.

    :return: ``name``, ``state`` (one of :data:`STATES`) and what the files tell: ``steps`` / ``total`` (the steps
        the training is planned to take in all), ``task_steps`` (each source's own) / ``timesteps_per_task``,
        ``policy_train_s`` / ``max_train_s``, ``resumes``, ``checkpoint_age_s``, ``progress_age_s``,
        ``last_point`` (the last learning-curve point), ``stale`` (checkpoints set aside) and ``holder``
        (the host and process id running it now, where one holds its claim).
    """
    now = time.time() if now is None else now
    total = spec.planned_timesteps if spec.kind == "transfer" else spec.finetune_steps
    row: dict[str, Any] = {"name": spec.name, "state": "not started", "total": total, "max_train_s": spec.max_train_s}
    row["timesteps_per_task"] = spec.timesteps_per_task if spec.kind == "transfer" else None
    if not os.path.isdir(folder):
        return row
    row["stale"] = sorted(name for name in os.listdir(folder) if name.startswith("checkpoint.stale-"))
    row["holder"] = claim_holder(folder)
    result = _read_json(os.path.join(folder, RESULT_FILE))
    if result is not None and result.get("complete") and result.get("spec") == spec.to_dict():
        row["state"] = "finished"
    trained = _read_json(os.path.join(folder, TRAINED_FILE))
    if trained is not None and trained.get("spec") == spec.to_dict():
        timing = trained.get("timing_s", {})
        row.update(steps=trained.get("num_timesteps"), policy_train_s=timing.get("policy_train"))
        row.update(task_steps=trained.get("task_timesteps"))
        row.update(resumes=trained.get("resumes"), last_point=_last_point(trained.get("curve")))
        if row["state"] != "finished":
            row["state"] = "adapting"
        return row
    if row["state"] == "finished":
        return row
    progress = _read_json(os.path.join(folder, PROGRESS_FILE))
    if progress is not None:
        age = _age_s(os.path.join(folder, PROGRESS_FILE), now)
        row.update(state="started", steps=progress.get("steps"), progress_age_s=age, task_steps=progress.get("task_steps"))
        # a fine-tuning run: its own budget, and its curve so far (newer than its checkpoint's)
        row.update(total=progress.get("total", row["total"]), last_point=_last_point(progress.get("curve")))
    checkpoint = os.path.join(folder, CHECKPOINT_FILE)
    if os.path.exists(checkpoint):
        saved = _checkpoint_state(checkpoint, spec)
        if row.get("last_point"):  # the progress file's curve is the newer
            saved.pop("last_point", None)
        row.update(state="training", checkpoint_age_s=_age_s(checkpoint, now), **saved)
    if row["state"] == "not started" and row["holder"]:
        row["state"] = "started"  # claimed, before its first progress file (a fine-tuning run adapting, say)
    return row


def grid_specs(config: dict[str, Any], out_dir: str) -> list[RunSpec]:
    """Every run of the grid ``config`` describes (a fine-tuning grid: its second stage where the first gave z)."""
    if config.get("kind") != "finetune":
        return transfer_specs(config)
    first = finetune_specs(config)
    z_by_seed = {}
    for spec in first:
        result = _read_json(os.path.join(run_dir(out_dir, spec), RESULT_FILE))
        if spec.method == "finetune" and result is not None and result.get("complete"):
            z_by_seed[spec.seed] = result["figures"]["task_rep"]["z"]
    return first + (finetune_specs(config, z_by_seed) if z_by_seed else [])


def grid_status(out_dir: str) -> dict[str, Any]:
    """The grid's configuration summary and every run's :func:`run_status`.

    :raises FileNotFoundError: if ``out_dir`` holds no ``config.json``.
    """
    path = os.path.join(out_dir, CONFIG_FILE)
    config = _read_json(path)
    if config is None:
        raise FileNotFoundError(f"{path} not found: {out_dir!r} is not a benchmark output folder")
    now = time.time()
    rows = [run_status(spec, run_dir(out_dir, spec), now) for spec in grid_specs(config, out_dir)]
    return {"out": out_dir, "kind": config.get("kind", "transfer"), "family": config.get("family"), "runs": rows}


def _k(steps: int | None) -> str:
    if steps is None:
        return "-"
    if steps >= 1_000_000:
        return f"{steps / 1e6:.2f}M"
    return f"{steps / 1e3:.0f}k" if steps >= 10_000 else str(steps)


def _minutes(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds / 60:.0f} min"


def _task_label(task: str) -> str:
    """``mattar/Spread-4-v0`` -> ``4``; other ids as they are."""
    name = task.split("/")[-1].removesuffix("-v0")
    return name.rsplit("-", 1)[-1] if "-" in name else name


def format_status(status: dict[str, Any]) -> str:
    """:func:`grid_status` as a table, one line per run."""
    rows: Sequence[dict[str, Any]] = status["runs"]
    counts = {state: sum(r["state"] == state for r in rows) for state in reversed(STATES)}
    summary = ", ".join(f"{n} {state}" for state, n in counts.items() if n)
    lines = [f"{status['out']}: {status['kind']} grid, {status['family']}, {len(rows)} runs ({summary})", ""]
    lines.append("| run | state | steps | policy training | resumes | saved | last curve point (success) |")
    lines.append("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        cap = f" / {_minutes(r['max_train_s'])}" if r.get("max_train_s") else ""
        clock = _minutes(r.get("policy_train_s")) + (cap if r.get("policy_train_s") is not None else "")
        saved = f"{_minutes(r['checkpoint_age_s'])} ago" if r.get("checkpoint_age_s") is not None else "-"
        point = r.get("last_point")
        curve = "-"
        if point:
            curve = f"@{_k(point['steps'])}: " + ", ".join(f"{_task_label(t)} {s:.2f}" for t, s in point["success"].items())
        steps = f"{_k(r.get('steps'))} / {_k(r['total'])}" if r.get("steps") is not None else "-"
        if r.get("timesteps_per_task") and r.get("task_steps"):  # where each source stands against its own budget
            each = ", ".join(f"{_task_label(task)} {_k(n)}" for task, n in r["task_steps"].items())
            steps += f"; per task {each} / {_k(r['timesteps_per_task'])}"
        if r.get("progress_age_s") is not None:
            steps += f" ({_minutes(r['progress_age_s'])} ago)"
        resumes = "-" if r.get("resumes") is None else str(r["resumes"])
        holder = r.get("holder")
        state = r["state"] + (f" (pid {holder['pid']} on {holder['host']})" if holder else "")
        lines.append(f"| {r['name']} | {state} | {steps} | {clock} | {resumes} | {saved} | {curve} |")
    for r in rows:
        if r.get("checkpoint_error"):
            lines.append(f"\n{r['name']}: {r['checkpoint_error']}")
        for name in r.get("stale", []):
            lines.append(f"\n{r['name']}: {name} is a checkpoint of another spec, kept aside (delete it if not needed)")
    return "\n".join(lines)
