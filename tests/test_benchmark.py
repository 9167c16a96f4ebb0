"""The transfer benchmark runner: configuration, resumable grid, backends, tables, plots, JSON.

Most tests drive the runner with small fake run functions (deterministic figures, no learning),
so they check the plumbing exactly; ``test_real_tiny_transfer_end_to_end`` runs the real MATTAR
on the tiny profile through the command line.
"""

from __future__ import annotations

import gc
import json
import os
import pathlib
import re
import sys
import warnings
import weakref

import numpy as np
import pytest

from sb3_mattar.benchmark import (
    RunFailedError,
    RunSpec,
    finetune_runs,
    rebuild_report,
    resolve_config,
    run_grid,
    transfer_benchmark,
)
from sb3_mattar.benchmark.cli import main, steps
from sb3_mattar.benchmark.paper import paper_cell
from sb3_mattar.benchmark.profiles import METHODS, paper_key, task_label
from sb3_mattar.benchmark.runs import methods_to_train
from sb3_mattar.benchmark.suite import finetune_benchmark, transfer_specs
from sb3_mattar.benchmark.tables import summarise_transfer, transfer_report
from sb3_mattar.mattar.task_rep import TaskRepresentation

ROOT = pathlib.Path(__file__).resolve().parents[1]
CELL = re.compile(r"^(\d+\.\d+) ± (\d+\.\d+) / (?:(\d+\.\d+) ± (\d+\.\d+)|n/a)$")
CALLS = "calls.log"


# -- fake run functions (module level: worker processes and Ray import them) --------------------


def _fake_metrics(rng: np.random.Generator) -> dict[str, float]:
    return {
        "success_rate": float(rng.uniform()),
        "mean_return": float(rng.normal()),
        "mean_length": float(rng.integers(5, 25)),
    }


def fake_transfer_run(spec: RunSpec, folder: str) -> dict:
    """Deterministic figures from (method, seed); logs each call so tests can count them."""
    rng = np.random.default_rng([spec.seed, list(METHODS).index(spec.method)])
    tasks = [*spec.sources, *spec.unseen]
    evals = {spec.method: {t: _fake_metrics(rng) for t in tasks}}
    if spec.method == "mattar":
        evals["zero_task_rep"] = {t: _fake_metrics(rng) for t in tasks}
    reps = {}
    if METHODS[spec.method].adapts:
        for unseen in spec.unseen:
            mu = rng.dirichlet(np.ones(len(spec.sources)))
            errors = rng.uniform(size=len(spec.sources))
            rep = TaskRepresentation(
                unseen,
                dict(zip(spec.sources, mu.tolist(), strict=True)),
                rng.normal(size=4),
                [1.0, 0.5],
                dict(zip(spec.sources, errors.tolist(), strict=True)),
            )
            reps[unseen] = rep.to_dict()
    n_points = max(1, spec.planned_timesteps // max(1, spec.curve_every))
    curve = {
        "steps": [spec.curve_every * (k + 1) for k in range(n_points)],
        "success": {s: rng.uniform(size=n_points).tolist() for s in spec.sources},
    }
    with open(os.path.join(folder, "model.zip"), "wb") as f:
        f.write(b"not a model")
    with open(os.path.join(folder, CALLS), "a") as f:
        f.write(f"{spec.name}\n")
    figures = {"eval": evals, "task_reps": reps, "curve": curve, "timing_s": {}}
    if spec.timesteps_per_task is not None:  # what a run with a budget per task records (seeded counts)
        figures["task_timesteps"] = {s: spec.timesteps_per_task + int(rng.integers(0, 50)) for s in spec.sources}
        figures["task_updates"] = {s: int(rng.integers(1, 100)) for s in spec.sources}
    return figures


def failing_run(spec: RunSpec, folder: str) -> dict:
    if spec.seed == 1:
        raise RuntimeError("seed 1 is broken")
    return fake_transfer_run(spec, folder)


def fake_finetune_run(spec: RunSpec, folder: str) -> dict:
    rng = np.random.default_rng([spec.seed, len(spec.method)])
    target = spec.unseen[0]
    if spec.method == "scratch_rep":
        # stage 2 must receive the z that stage 1's fine-tuning run of the same seed inferred
        assert spec.model_kwargs["task_z"] == [float(spec.seed)] * 4
    rep = TaskRepresentation(target, {s: 1 / len(spec.sources) for s in spec.sources}, np.full(4, spec.seed)).to_dict()
    curve = {
        "steps": [100, 200],
        "success": {target: rng.uniform(size=2).tolist()},
        "return": {target: rng.uniform(size=2).tolist()},
    }
    zero_shot = None if spec.method == "scratch_no_rep" else _fake_metrics(rng)
    return {
        "curve": curve,
        "task_rep": rep if spec.method == "finetune" else None,
        "zero_shot": zero_shot,
        "final": _fake_metrics(rng),
    }


# -- helpers ----------------------------------------------------------------------------------


def tiny_config(**overrides) -> dict:
    return resolve_config("spread", "tiny", command="test", **overrides)


def table_rows(report: str) -> dict[str, list[str]]:
    """Rows of the first Markdown table of the report (the transfer table): label -> cells."""
    block = report.split("## Zero-shot success rate")[1].split("\n## ")[0]
    lines = [line for line in block.splitlines() if line.startswith("|")]
    rows = {}
    for line in lines[3:]:  # group header, separator, task labels
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def stored_results(out: str) -> list[dict]:
    runs = os.path.join(out, "runs")
    results = []
    for name in sorted(os.listdir(runs)):
        with open(os.path.join(runs, name, "result.json")) as f:
            results.append(json.load(f))
    return results


def n_calls(out: str) -> int:
    runs = os.path.join(out, "runs")
    total = 0
    for name in os.listdir(runs):
        path = os.path.join(runs, name, CALLS)
        if os.path.exists(path):
            with open(path) as f:
                total += len(f.read().split())
    return total


def check_transfer_outputs(out: str, config: dict) -> None:
    """Every output file exists and every cell of every table parses; figures match the runs."""
    for name in ("config.json", "report.md", "results.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    with open(os.path.join(out, "report.md")) as f:
        report = f.read()
    rows = table_rows(report)
    labels = [METHODS[m].label for m in config["methods"]]
    assert list(rows) == labels
    tasks = config["sources"] + config["unseen"]
    results = stored_results(out)
    for key, label in zip(config["methods"], labels, strict=True):
        assert len(rows[label]) == len(tasks)
        for task, cell in zip(tasks, rows[label], strict=True):
            match = CELL.match(cell)
            assert match, f"cell {cell!r} of row {label!r} does not parse"
            ours = [r["figures"]["eval"][key][task]["success_rate"] for r in results if key in r["figures"]["eval"]]
            assert float(match.group(1)) == pytest.approx(np.mean(ours), abs=0.005)
            assert float(match.group(2)) == pytest.approx(np.std(ours), abs=0.005)
            paper = paper_cell(config["family"], label, paper_key(task))
            assert (match.group(3) is None) == (paper is None)
            if paper:
                assert float(match.group(3)) == pytest.approx(paper[0])
    # Table 6 (mu) of MATTAR: one row per source, one number per unseen task; mu sums to 1 per seed
    if "mattar" in config["methods"]:
        mu_block = report.split("## Learned mu per unseen task (MATTAR")[1].split("\n## ")[0]
        mu_rows = [line for line in mu_block.splitlines() if line.startswith("|")][2:]
        assert len(mu_rows) == len(config["sources"])
        for line in mu_rows:
            for cell in [c.strip() for c in line.strip("|").split("|")][1:]:
                # "ours / paper" where the paper's Table 6 has the column (SMAC's 4m, 10m_vs_12m, ...)
                assert re.match(r"^\d+\.\d+ ± \d+\.\d+( / \d\.\d\d)?$", cell), cell
    for source in config["sources"]:
        assert os.path.getsize(os.path.join(out, f"learning_curves_{task_label(source)}.png")) > 1000
    with open(os.path.join(out, "results.json")) as f:
        data = json.load(f)
    assert data["config"] == config
    assert set(data["versions"]) >= {"sb3_mattar", "torch", "stable-baselines3", "gymnasium", "pettingzoo", "numpy"}
    assert data["wall_time_s"] is None or data["wall_time_s"] >= 0
    assert len(data["runs"]) == len(transfer_specs(config))
    for result in results:
        assert result["complete"] and result["spec"]["timesteps"] == config["timesteps"]
        assert os.path.exists(
            os.path.join(out, "runs", f"{result['spec']['method']}_seed{result['spec']['seed']}", "model.zip")
        )


# -- tests ------------------------------------------------------------------------------------


def test_spread_profiles_carry_spreads_own_settings_and_resolve_to_the_committed_grids():
    """The Spread grids in docs/results/ ran with --model-kwargs; the profiles now hold the same settings, so
    the documented commands without the flag resolve to the same run specs (and resume those runs)."""
    for profile, folder in (("paper", "spread_paper"), ("quick", "spread_quick_v3_paperkw")):
        with open(ROOT / "docs" / "results" / folder / "config.json") as f:
            committed = json.load(f)["model_kwargs"]
        assert resolve_config("spread", profile, command="x")["model_kwargs"] == committed
    # the other families keep the library's gamma and learning rate
    for family in ("gather", "navigation"):
        kwargs = resolve_config(family, "paper", command="x")["model_kwargs"]
        assert "gamma" not in kwargs and "learning_rate" not in kwargs and kwargs["gradient_steps"] == 0.25


def test_config_resolution_and_errors():
    config = tiny_config()
    assert config["sources"] == ["mattar/Spread-2-v0", "mattar/Spread-4-v0"]
    assert config["unseen"] == ["mattar/Spread-3-v0"]
    assert config["seeds"] == 1
    paper = resolve_config("gather", "paper", timesteps=12_345, command="x")
    assert paper["unseen"] == ["mattar/Gather-3-v0", "mattar/Gather-5-v0", "mattar/Gather-10-v0", "mattar/Gather-15-v0"]
    assert (paper["timesteps"], paper["seeds"], paper["adapt_steps"], paper["eval_episodes"]) == (12_345, 5, 50_000, 32)
    nav = resolve_config("navigation", "quick", command="x")
    assert len(nav["sources"]) == 8 and nav["unseen"] == [f"mattar/Navigation-unseen-{k}-v0" for k in range(8)]
    # epsilon anneals per task: the quick profile's decay is a fifth of each source's share of the steps
    assert nav["model_kwargs"]["exploration_steps"] == 2_500
    assert resolve_config("spread", "quick", command="x")["model_kwargs"]["exploration_steps"] == 5_000
    assert resolve_config("spread", "paper", command="x")["model_kwargs"]["exploration_steps"] == 50_000
    given = resolve_config("spread", "quick", model_kwargs={"exploration_steps": 7}, command="x")
    assert given["model_kwargs"]["exploration_steps"] == 7
    with pytest.raises(ValueError, match="unknown task family 'spred'"):
        resolve_config("spred", "tiny")
    with pytest.raises(ValueError, match="unknown profile"):
        resolve_config("spread", "huge")
    with pytest.raises(ValueError, match="both source and unseen"):
        resolve_config("spread", "tiny", sources=["2", "3"], unseen=["3"])
    assert steps("2e6") == 2_000_000 and steps("50000") == 50_000
    with pytest.raises(Exception, match="whole number"):
        steps("1.5")
    # 0 task rep. is the trained MATTAR model fed z = 0: it adds no training run of its own
    assert methods_to_train(["mattar", "zero_task_rep", "no_task_rep"]) == ["mattar", "no_task_rep"]
    assert methods_to_train(["0 task rep."]) == ["mattar"]


class _Resolved(Exception):
    """Raised in place of running a grid: the test wants only its configuration."""


def test_the_authors_preset_builds_their_learner_over_any_profile():
    """--preset authors: RMSprop 5e-4, 1-step targets, gamma 0.99, 32 episodes for every task, a shuffled task order,
    12 episodes then 12 updates per task, the limit step terminal; over Spread's own settings, under --model-kwargs."""
    import torch as th

    from sb3_mattar.benchmark.runs import new_model

    config = resolve_config("spread", "tiny", preset="authors", model_kwargs={"buffer_size": 100}, command="x")
    kwargs = config["model_kwargs"]
    assert config["preset"] == "authors" and kwargs["buffer_size"] == 100  # the command's own option wins
    assert (kwargs["gamma"], kwargs["learning_rate"], kwargs["batch_agents"]) == (0.99, 5e-4, None)  # not Spread's
    json.dumps(config)  # a config is JSON
    spec = transfer_specs(config)[0]
    model = new_model(spec.sources, METHODS["mattar"], spec)
    assert isinstance(model.policy.optimizer, th.optim.RMSprop) and model.policy.agent_net.z_input == "last_layer"
    assert model.policy.agent_net.attention_per_type
    assert model.policy.optimizer.defaults["alpha"] == 0.99 and model.policy.optimizer.defaults["eps"] == 1e-5
    assert (model.td_lambda, model.gamma, model.max_grad_norm, model.n_envs) == (0.0, 0.99, 10.0, 12)
    assert (model.task_order, model.timeout_as_terminal, model.update_schedule) == ("shuffled", True, "per_task")
    assert all(model.task_batch_size(t) == 32 for t in spec.sources)
    assert "preset" not in resolve_config("spread", "tiny", command="x")
    from sb3_mattar.benchmark.cli import make_parser

    assert make_parser().parse_args(["transfer", "--preset", "authors", "--out", "x"]).preset == "authors"
    with pytest.raises(ValueError, match="unknown preset 'mine'; presets: \\['authors'\\]"):
        resolve_config("spread", "tiny", preset="mine", command="x")


def test_the_paper_profile_is_2m_env_steps_per_source_task(tmp_path, monkeypatch):
    """The authors' loop gives each source task its own 2M env steps (no cap in all) and anneals epsilon over 50k
    steps on each; the budget flags replace a profile's budget, alone or together."""
    from sb3_mattar.benchmark import suite

    for family in ("spread", "gather", "navigation"):
        config = resolve_config(family, "paper", command="x")
        assert (config["timesteps"], config["timesteps_per_task"]) == (None, 2_000_000), family
        # each task's own 50k, whatever the number of sources (eight Navigation goals too), not 200k
        assert config["model_kwargs"]["exploration_steps"] == 50_000, family
        spec = transfer_specs(config)[0]
        assert spec.timesteps_per_task == 2_000_000 and spec.timesteps is None
        assert spec.planned_timesteps == 2_000_000 * len(config["sources"])
    # --timesteps alone: a budget in all, as before the profile had one per task
    alone = resolve_config("spread", "paper", timesteps=100_000, command="x")
    assert (alone["timesteps"], alone["timesteps_per_task"]) == (100_000, None)
    assert transfer_specs(alone)[0].planned_timesteps == 100_000
    # the cheap profiles keep their budget in all; a budget per task replaces it, with or without a cap in all
    assert (tiny_config()["timesteps"], tiny_config()["timesteps_per_task"]) == (2_000, None)
    per_task = resolve_config("spread", "quick", timesteps_per_task=30_000, command="x")
    assert (per_task["timesteps"], per_task["timesteps_per_task"]) == (None, 30_000)
    # quick's epsilon anneals over a fifth of each task's own steps: its budget per task here
    assert per_task["model_kwargs"]["exploration_steps"] == 6_000
    both = resolve_config("spread", "quick", timesteps=50_000, timesteps_per_task=30_000, command="x")
    assert (both["timesteps"], both["timesteps_per_task"]) == (50_000, 30_000)
    assert transfer_specs(both)[0].planned_timesteps == 50_000  # the cap in all ends it before 4 x 30k
    with pytest.raises(ValueError, match="timesteps_per_task must be an int >= 1"):
        resolve_config("spread", "tiny", timesteps_per_task=0, command="x")
    with pytest.raises(ValueError, match="RunSpec.timesteps must be a non-negative int"):
        RunSpec(**{**transfer_specs(per_task)[0].to_dict(), "timesteps_per_task": None})
    with pytest.raises(ValueError, match="RunSpec.timesteps_per_task must be an int >= 1"):
        RunSpec(**{**transfer_specs(per_task)[0].to_dict(), "timesteps_per_task": 0})
    # a spec without a budget per task keeps its dict (the committed results' specs), one with it round-trips
    assert "timesteps_per_task" not in transfer_specs(alone)[0].to_dict()
    spec = transfer_specs(per_task)[0]
    assert RunSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec

    # the command line: --timesteps-per-task sets it for any profile
    configs = []

    def capture(out, config, **_):
        configs.append(config)
        raise _Resolved

    monkeypatch.setattr(suite, "transfer_benchmark", capture)
    monkeypatch.setenv("SB3_MATTAR_CHECKPOINT_S", "600")  # main() sets it for its workers; restored afterwards
    for argv in (["--profile", "tiny", "--timesteps-per-task", "3e3"], ["--timesteps-per-task", "1e5", "--timesteps", "3e5"]):
        with pytest.raises(_Resolved):
            main(["transfer", *argv, "--out", str(tmp_path / "x")])
    assert [(c["profile"], c["timesteps"], c["timesteps_per_task"]) for c in configs] == [
        ("tiny", None, 3_000),
        ("paper", 300_000, 100_000),
    ]


def test_the_report_says_which_budget_the_runs_used(tmp_path):
    per_task = tiny_config(timesteps_per_task=600)
    transfer_benchmark(str(tmp_path / "per_task"), per_task, run_fn=fake_transfer_run, progress=False)
    check_transfer_outputs(str(tmp_path / "per_task"), per_task)
    with open(tmp_path / "per_task" / "report.md") as f:
        report = f.read()
    assert "Budget: 1 seed(s), 600 env steps per source task per run," in report
    assert "Training budget: 600 env steps per source task per run (`--timesteps-per-task`): each source task stops" in report
    # each run's steps and updates on each source, from its figures
    table = report.split("## Env steps and updates per source task")[1].split("\n## ")[0]
    for result in stored_results(str(tmp_path / "per_task")):
        figures = result["figures"]
        steps, updates = figures["task_timesteps"], figures["task_updates"]
        label = METHODS[result["spec"]["method"]].label
        cells = " | ".join(f"{steps[s]:,} ({updates[s]:,} updates)" for s in per_task["sources"])
        assert f"| {label} | {result['spec']['seed']} | {cells} |" in table, table
    in_all = tiny_config()
    transfer_benchmark(str(tmp_path / "in_all"), in_all, run_fn=fake_transfer_run, progress=False)
    with open(tmp_path / "in_all" / "report.md") as f:
        report = f.read()
    assert "Budget: 1 seed(s), 2,000 training steps in all per run," in report
    assert "Training budget: 2,000 training steps in all per run (`--timesteps`): the sources take turns" in report
    both = tiny_config(timesteps=1_000, timesteps_per_task=600)
    transfer_benchmark(str(tmp_path / "both"), both, run_fn=fake_transfer_run, progress=False)
    with open(tmp_path / "both" / "report.md") as f:
        text = "600 env steps per source task and at most 1,000 in all per run (`--timesteps-per-task` and `--timesteps`)"
        assert text in f.read()


def test_the_committed_results_without_counts_per_task_still_make_a_report():
    """docs/results/ holds runs whose specs and figures have no budget per task: they read as a budget in all."""
    folder = ROOT / "docs" / "results" / "spread_paper"
    with open(folder / "config.json") as f:
        config = json.load(f)
    results = [json.loads(path.read_text()) for path in sorted(folder.glob("*_result.json"))]
    assert results and all(RunSpec(**r["spec"]).timesteps_per_task is None for r in results)
    summary = summarise_transfer(results)
    assert all(run["task_timesteps"] is None for entry in summary.values() for run in entry["training"])
    report = transfer_report(summary, config)
    assert "Budget: 3 seed(s), 2,000,000 training steps in all per run," in report
    assert report.split("## Env steps and updates per source task")[1].split("\n## ")[0].strip() == "n/a"


def test_transfer_grid_tables_and_resume(tmp_path):
    out = str(tmp_path / "spread")
    config = tiny_config(seeds=2)
    transfer_benchmark(out, config, run_fn=fake_transfer_run, progress=False)
    check_transfer_outputs(out, config)
    assert n_calls(out) == 4  # 2 trained methods x 2 seeds
    with open(os.path.join(out, "report.md")) as f:
        first = f.read()
    # the options the runs were built with are in the report, not only the profile's note
    assert f"`{json.dumps(config['model_kwargs'], sort_keys=True)}`" in first
    assert '"buffer_size": 200' in first

    # rerun: every run finished, nothing is run again, the report is the same
    transfer_benchmark(out, config, run_fn=fake_transfer_run, progress=False)
    assert n_calls(out) == 4
    # a deleted run is run again, alone
    os.remove(os.path.join(out, "runs", "mattar_seed1", "result.json"))
    transfer_benchmark(out, config, run_fn=fake_transfer_run, progress=False)
    assert n_calls(out) == 5
    with open(os.path.join(out, "report.md")) as f:
        assert f.read() == first
    # the report rebuilds from the stored runs alone
    os.remove(os.path.join(out, "report.md"))
    rebuild_report(out)
    with open(os.path.join(out, "report.md")) as f:
        assert f.read() == first
    # a different budget in the same folder is refused rather than mixed into one table
    with pytest.raises(ValueError, match="another configuration"):
        transfer_benchmark(out, tiny_config(seeds=2, timesteps=999), run_fn=fake_transfer_run, progress=False)


def test_failed_run_does_not_lose_the_others(tmp_path):
    out = str(tmp_path / "fail")
    with pytest.raises(RunFailedError, match="seed 1 is broken"):
        transfer_benchmark(out, tiny_config(seeds=2, methods=["mattar"]), run_fn=failing_run, progress=False)
    assert os.path.exists(os.path.join(out, "runs", "mattar_seed0", "result.json"))
    assert not os.path.exists(os.path.join(out, "runs", "mattar_seed1", "result.json"))


class _Cyclic:
    """Stands for a trained model: it refers to itself, so only the cyclic collector frees it."""

    def __init__(self) -> None:
        self.me = self


_RUN_MODELS: list[weakref.ref] = []


def cyclic_model_run(spec: RunSpec, folder: str) -> dict:
    _RUN_MODELS.append(weakref.ref(_Cyclic()))
    return fake_transfer_run(spec, folder)


def test_a_finished_runs_model_is_freed_before_the_next_run(tmp_path):
    """Runs one after the other in one process (``--n-jobs 1``) must not keep the finished runs' models."""
    _RUN_MODELS.clear()
    was_enabled = gc.isenabled()
    gc.disable()  # as when the automatic collector has not come round yet
    try:
        transfer_benchmark(
            str(tmp_path / "gc"), tiny_config(seeds=2, methods=["mattar"]), run_fn=cyclic_model_run, progress=False
        )
        assert len(_RUN_MODELS) == 2
        assert [ref() for ref in _RUN_MODELS] == [None, None]
    finally:
        if was_enabled:
            gc.enable()


def test_parallel_processes_match_sequential(tmp_path):
    config = tiny_config(seeds=2)
    tables = {}
    for n_jobs in (1, 2):
        out = str(tmp_path / f"jobs{n_jobs}")
        transfer_benchmark(out, config, n_jobs=n_jobs, run_fn=fake_transfer_run, progress=False)
        check_transfer_outputs(out, config)
        with open(os.path.join(out, "report.md")) as f:
            tables[n_jobs] = f.read()
    assert tables[1] == tables[2]
    with pytest.raises(ValueError, match="n_jobs must be an int >= 1"):
        run_grid(transfer_specs(config), str(tmp_path / "x"), fake_transfer_run, n_jobs=0)


def test_ray_backend_matches_local(tmp_path):
    ray = pytest.importorskip("ray", reason="ray is an optional extra (pip install ray)")
    # Ray workers import this test module by value, not from a path they may not have.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # one local Ray for the whole test
    try:
        config = tiny_config(seeds=2)
        reports = {}
        for backend in ("local", "ray"):
            out = str(tmp_path / backend)
            transfer_benchmark(out, config, backend=backend, run_fn=fake_transfer_run, progress=False)
            check_transfer_outputs(out, config)
            assert n_calls(out) == 4  # the worker's files came back into the run folders
            with open(os.path.join(out, "report.md")) as f:
                reports[backend] = f.read()
        assert reports["ray"] == reports["local"]
        # the real MATTAR run as a Ray task (the cheapest row: no phase 1, no adaptation)
        out = str(tmp_path / "real")
        config = tiny_config(methods=["no_task_rep"])
        transfer_benchmark(out, config, backend="ray", progress=False)
        check_transfer_outputs(out, config)
        assert os.path.getsize(os.path.join(out, "runs", "no_task_rep_seed0", "model.zip")) > 1000
    finally:
        ray.shutdown()


def test_finetune_two_stages(tmp_path):
    out = str(tmp_path / "ft")
    config = {**resolve_config("spread", "tiny", seeds=2, command="test"), "init_from": None}
    data = finetune_benchmark(out, config, run_fn=fake_finetune_run, progress=False)
    assert set(data["summary"]) == {"finetune", "scratch_no_rep", "scratch_rep"}
    assert data["summary"]["scratch_no_rep"]["zero_shot"]["n"] == 0
    with open(os.path.join(out, "finetune_report.md")) as f:
        text = f.read()
    assert f"`{json.dumps(config['model_kwargs'], sort_keys=True)}`" in text
    lines = [line for line in text.splitlines() if line.startswith("| ") and "±" in line]
    assert len(lines) == 3
    # success and mean return, zero-shot and final; "from scratch w/o repr." has no zero-shot figure
    assert [line.count("±") for line in lines] == [4, 2, 4]
    for key, runs in (("finetune", 2), ("scratch_rep", 2)):
        returns = [r["figures"]["final"]["mean_return"] for r in data["runs"] if r["spec"]["method"] == key]
        assert len(returns) == runs and data["summary"][key]["final_return"]["mean"] == pytest.approx(np.mean(returns))
    assert os.path.getsize(os.path.join(out, "finetune_3.png")) > 1000
    assert os.path.getsize(os.path.join(out, "finetune_3_return.png")) > 1000
    assert data["plots"] == ["finetune_3.png", "finetune_3_return.png"]
    assert len(data["runs"]) == 6


def test_real_tiny_transfer_end_to_end(tmp_path, capsys, monkeypatch):
    """The acceptance test: the real MATTAR, the tiny profile, through the command line."""
    out = str(tmp_path / "tiny")
    assert main(["transfer", "--profile", "tiny", "--family", "spread", "--out", out, "--no-progress"]) == 0
    with open(os.path.join(out, "config.json")) as f:
        config = json.load(f)
    check_transfer_outputs(out, config)
    assert "Zero-shot success rate" in capsys.readouterr().out
    with open(os.path.join(out, "report.md")) as f:
        training = f.read().split("## Training")[1]
    # one row per trained method, each run's steps and wall-clock
    assert re.search(r"\| MATTAR \| 0\.00M steps, \d+ min \|", training), training
    assert re.search(r"\| w/o task rep\. \| 0\.00M steps, \d+ min \|", training), training
    for result in stored_results(out):
        assert result["figures"]["num_timesteps"] >= config["timesteps"]
        # collection throughput: every phase-2 step was collected by the family's batched numpy core
        throughput = result["figures"]["throughput"]
        # a budget in all: each source's own steps and updates are recorded all the same
        task_steps, task_updates = result["figures"]["task_timesteps"], result["figures"]["task_updates"]
        assert set(task_steps) == set(task_updates) == set(config["sources"])
        assert sum(task_steps.values()) == result["figures"]["num_timesteps"] and min(task_updates.values()) > 0
        assert set(throughput["vec_env"].values()) == {"TeamVecEnv[SpreadCore]"}
        assert throughput["collect"]["env_steps"] == result["figures"]["num_timesteps"]
        assert throughput["collect"]["env_steps_per_s"] > 0 and throughput["train_env_steps_per_s"] > 0
        curve = result["figures"]["curve"]
        assert curve["steps"] and curve["steps"][-1] >= config["timesteps"]
        # the network each run trained, so a report can tell when a grid mixes networks
        assert result["figures"]["network"]["policy"] == "PINPolicy"
        assert result["figures"]["network"]["last_action"] is True
        if result["spec"]["method"] == "mattar":
            mu = result["figures"]["task_reps"][config["unseen"][0]]["weights"]
            assert set(mu) == set(config["sources"]) and sum(mu.values()) == pytest.approx(1.0, abs=1e-4)
            # the paper's mu objective on the same samples, evaluated zero-shot beside the default's
            paper = result["figures"]["objectives"]["paper"]
            assert paper["transfer_kwargs"] == {"lambda_loc": 0.0}
            assert set(paper["eval"]) == set(config["unseen"])
            assert sum(paper["task_reps"][config["unseen"][0]]["weights"].values()) == pytest.approx(1.0, abs=1e-4)
        else:
            assert result["figures"]["objectives"] is None
    with open(os.path.join(out, "report.md")) as f:
        section = f.read().split("mu's objective with and without the locality term")[1]
    assert re.search(r"\| MATTAR, the paper's objective \(lambda_loc = 0\) \| \d\.\d\d ± ", section), section

    # the fine-tuning comparison, from the trained MATTAR model of the transfer benchmark;
    # where each variant's exploration of the target starts, as learn_on() finds the model
    starts = []

    def spy(model, task, steps, callback):
        starts.append(model._initial_epsilon(task))
        return real_learn_on(model, task, steps, callback)

    real_learn_on = finetune_runs.learn_on
    monkeypatch.setattr(finetune_runs, "learn_on", spy)
    ft_out = str(tmp_path / "finetune")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["finetune", "--profile", "tiny", "--init-from", out, "--out", ft_out, "--no-progress"]) == 0
    # trained with the profile's settings: the loaded model and the from-scratch runs share them
    assert not [w for w in caught if "fine-tunes with its own" in str(w.message)]
    with open(os.path.join(ft_out, "finetune_results.json")) as f:
        data = json.load(f)
    assert set(data["summary"]) == {"finetune", "scratch_no_rep", "scratch_rep"}
    runs = {r["spec"]["method"]: r for r in data["runs"]}
    assert runs["finetune"]["spec"]["init_from"] == os.path.join(out, "runs", "mattar_seed0")
    # learning from scratch with z is fed the very z that fine-tuning inferred
    assert runs["scratch_rep"]["spec"]["model_kwargs"]["task_z"] == runs["finetune"]["figures"]["task_rep"]["z"]
    for run in runs.values():
        curve = run["figures"]["curve"]
        assert curve["steps"][0] == 0 and curve["steps"][-1] >= config["finetune_steps"]
        # each point is a success rate over curve_episodes episodes: k / curve_episodes
        n = config["curve_episodes"]
        assert all(0.0 <= x <= 1.0 and (x * n) == round(x * n) for x in curve["success"][config["unseen"][0]])
        # a mean return at every point (Spread: the success reward, so return = success rate here)
        assert curve["return"][config["unseen"][0]] == pytest.approx(curve["success"][config["unseen"][0]])
        # its progress file carries the curve too (newer than its checkpoint's: `benchmark status` reads it)
        with open(os.path.join(ft_out, "runs", run["spec"]["method"] + "_seed0", "progress.json")) as f:
            progress = json.load(f)
        assert progress["total"] == config["finetune_steps"] and progress["steps"] <= curve["steps"][-1]
        assert progress["curve"]["steps"] == curve["steps"][: len(progress["curve"]["steps"])]
    assert os.path.getsize(os.path.join(ft_out, "finetune_3.png")) > 1000
    # settings the loaded model was not trained with apply to the from-scratch runs only: the user is told
    other = ["--model-kwargs", '{"gamma": 0.9}', "--seeds", "1", "--out", str(tmp_path / "ft_gamma"), "--no-progress"]
    with pytest.warns(UserWarning, match=r"fine-tunes with its own gamma=0\.99 \(from scratch: 0\.9\)"):
        assert main(["finetune", "--profile", "tiny", "--init-from", out, *other]) == 0

    # by default the fine-tuned policy explores the target at the final epsilon (the authors'); from scratch at 1
    assert starts[:2] == [0.05, 1.0]  # finetune, then scratch_rep (scratch_no_rep learns without learn_on)
    specs = {r["spec"]["method"]: r["spec"] for r in data["runs"]}
    assert specs["finetune"]["finetune_eps"] == 0.05
    assert "finetune_eps" not in specs["scratch_no_rep"] and "finetune_eps" not in specs["scratch_rep"]
    with open(os.path.join(ft_out, "finetune_report.md")) as f:
        assert "MATTAR fine-tuning starts at epsilon 0.05 on the target" in f.read()
    # --finetune-eps initial: the runs made before that default, exploring the target from the initial epsilon
    del starts[:]
    eps_out = str(tmp_path / "ft_eps")
    args = ["finetune", "--profile", "tiny", "--init-from", out, "--finetune-eps", "initial", "--out", eps_out]
    assert main([*args, "--no-progress"]) == 0
    assert starts == [1.0, 1.0]
    with open(os.path.join(eps_out, "finetune_results.json")) as f:
        assert "finetune_eps" not in {r["spec"]["method"]: r["spec"] for r in json.load(f)["runs"]}["finetune"]
    with open(os.path.join(eps_out, "finetune_report.md")) as f:
        assert "every variant starts at the model's initial epsilon" in f.read()
    with pytest.raises(SystemExit):
        main([*args[:-2], "--finetune-eps", "1.5", "--out", str(tmp_path / "bad")])


def test_real_tiny_run_with_a_budget_per_task_stops_each_task_at_its_own_steps(tmp_path):
    """The real MATTAR through the command line, the tiny profile with --timesteps-per-task: each source collects
    its own budget (within the rollout that reaches it) while the other goes on, and trained.json says so."""
    from sb3_mattar.benchmark.runs import TRAINED_FILE, load_model

    out, budget = str(tmp_path / "per_task"), 650
    argv = ["transfer", "--profile", "tiny", "--methods", "no_task_rep", "--timesteps-per-task", str(budget)]
    assert main([*argv, "--out", out, "--no-progress"]) == 0
    folder = os.path.join(out, "runs", "no_task_rep_seed0")
    with open(os.path.join(folder, TRAINED_FILE)) as f:
        trained = json.load(f)
    assert trained["spec"]["timesteps_per_task"] == budget and trained["spec"]["timesteps"] is None
    steps, updates = trained["task_timesteps"], trained["task_updates"]
    sources = ["mattar/Spread-2-v0", "mattar/Spread-4-v0"]
    assert set(steps) == set(updates) == set(sources)
    model = load_model(os.path.join(folder, "model.zip"))
    for task in sources:
        # a rollout finishes its n_envs episodes: a task ends within one rollout past its budget
        rollout = model.n_envs * model.get_task(task).episode_limit
        assert budget <= steps[task] < budget + rollout, (task, steps[task], rollout)
        assert updates[task] > 0
    assert trained["num_timesteps"] == sum(steps.values()) and trained["n_updates"] >= max(updates.values())
    assert trained["curve"]["steps"][-1] == trained["num_timesteps"]  # the curve reaches the final policy
    (result,) = stored_results(out)
    assert result["figures"]["task_timesteps"] == steps and result["figures"]["task_updates"] == updates
    with open(os.path.join(out, "report.md")) as f:
        report = f.read()
    assert f"Budget: 1 seed(s), {budget} env steps per source task per run," in report
    row = f"| w/o task rep. | 0 | {steps[sources[0]]:,} ({updates[sources[0]]:,} updates) | {steps[sources[1]]:,} "
    assert row in report


def test_navigation_case_study_section(tmp_path):
    out = str(tmp_path / "nav")
    config = resolve_config("navigation", "tiny", command="test")
    transfer_benchmark(out, config, run_fn=fake_transfer_run, progress=False)
    with open(os.path.join(out, "report.md")) as f:
        report = f.read()
    case = report.split("## Case study")[1]
    # unseen-0's goal (2, 9) is nearer source 0's goal (2, 7) than source 1's (2, 12)
    assert "- unseen-0: nearest source goals 0, 1; largest mu on" in case
    with open(os.path.join(out, "results.json")) as f:
        mu = json.load(f)["summary"]["mattar"]["weights"]["mattar/Navigation-unseen-0-v0"]
    top = max(mu, key=lambda s: mu[s]["mean"])
    assert f"largest mu on {task_label(top)} ({mu[top]['mean']:.2f})" in case


def test_cli_bad_input_is_a_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["report", "--out", str(tmp_path / "nothing")])
    assert exit_info.value.code == 2
    assert "is not a benchmark output folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["transfer", "--sources", "2", "3", "--unseen", "3", "--out", str(tmp_path / "x")])
    assert "both source and unseen" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["transfer", "--max-train-minutes", "0", "--out", str(tmp_path / "x")])
    assert "--max-train-minutes must be > 0" in capsys.readouterr().err


def test_cli_help_shows_defaults_profiles_and_families(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["transfer", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "(default: spread)" in out and "(default: paper)" in out and "(default: 1)" in out
    assert "(default: None)" not in out
    for profile in ("tiny ", "quick ", "paper "):
        assert f"\n  {profile}" in out, profile
    for family in ("spread", "gather", "navigation", "smax-marines", "smax-sz"):
        assert f"\n  {family} " in out, family
    assert "5 seed(s), 2,000,000 env steps per source task, 50,000 adaptation steps" in out
    assert "2 seed(s), 100,000 training steps in all, 5,000 adaptation steps" in out
    assert "--timesteps-per-task" in out


def test_git_commit_is_the_one_the_process_started_with(monkeypatch):
    """A commit made while a grid runs must not be recorded for the code imported before it."""
    from sb3_mattar.benchmark import spec as spec_module

    spec_module.git_commit.cache_clear()
    first = spec_module.git_commit()

    def moved_on(*args, **kwargs):
        raise AssertionError("git was asked again")

    monkeypatch.setattr(spec_module.subprocess, "run", moved_on)
    assert spec_module.git_commit() == first
    if first is not None:
        assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", first)


def test_grid_workers_record_the_grid_process_commit(tmp_path, monkeypatch):
    """A worker process spawned after a commit landed records the commit the grid started on, not HEAD."""
    from sb3_mattar.benchmark import runner
    from sb3_mattar.benchmark.spec import GIT_COMMIT_ENV

    started_on = "f" * 40  # not this checkout's HEAD: a worker reading git would record another commit
    monkeypatch.setattr(runner, "git_commit", lambda: started_on)
    monkeypatch.setenv(GIT_COMMIT_ENV, "")  # restored (unset) after the test: run_grid sets it
    out = str(tmp_path / "grid")
    data = transfer_benchmark(out, tiny_config(seeds=2), n_jobs=2, run_fn=fake_transfer_run, progress=False)
    assert len(data["runs"]) == 4
    assert {run["git_commit"] for run in data["runs"]} == {started_on}


def test_curve_resumed_from_a_file_without_returns_plots_what_it_has(tmp_path):
    """Checkpoints written before returns were kept resume with None for the old points."""
    from sb3_mattar.benchmark.plots import aligned_curves, plot_curves
    from sb3_mattar.benchmark.runs import LearningCurveCallback

    task = "mattar/Spread-2-v0"
    curve = LearningCurveCallback([task], every=100, n_episodes=2, seed=0)
    curve.load_state({"steps": [0, 100], "success": {task: [0.0, 0.5]}, "eval_time_s": 1.0, "next": 200})
    assert curve.to_dict()["return"] == {task: [None, None]}
    # a point recorded after the resume carries its return; the plot keeps only points with one
    curve.steps.append(200)
    curve.success[task].append(1.0)
    curve.returns[task].append(0.75)
    steps, values = aligned_curves([curve.to_dict()], task, metric="return")
    assert steps.tolist() == [200.0] and values.tolist() == [[0.75]]
    assert aligned_curves([{"steps": [0], "success": {task: [0.0]}}], task, metric="return") is None
    assert plot_curves({"a": [curve.to_dict()]}, task, str(tmp_path / "r.png"), metric="return") is not None


def test_a_report_warns_when_its_runs_trained_different_networks():
    from sb3_mattar.benchmark.suite import network_warning

    def result(method: str, seed: int, **network) -> dict:
        return {"spec": {"method": method, "seed": seed}, "figures": {"network": network or None}}

    same = [result("mattar", 0, agent_id_bits=0), result("no_task_rep", 0, agent_id_bits=0), result("mattar", 1)]
    assert network_warning(same) == ""
    mixed = [*same, result("no_task_rep", 1, agent_id_bits=4)]
    text = network_warning(mixed)
    assert "different networks" in text
    assert 'mattar seed 0, no_task_rep seed 0: `{"agent_id_bits": 0}`' in text
    assert 'no_task_rep seed 1: `{"agent_id_bits": 4}`' in text


def test_every_curve_point_plays_its_own_episodes_and_a_resumed_curve_continues_their_seeds(monkeypatch):
    """The points are independent samples (not one set of episodes replayed), and never the final evaluation's."""
    from sb3_mattar.benchmark import runs

    seeds: list[int] = []

    def fake_evaluate(model, task, n_episodes, seed, z=None):
        seeds.append(seed)
        return {"success_rate": 1.0, "mean_return": 0.0, "mean_length": 1.0}

    monkeypatch.setattr(runs, "evaluate_task", fake_evaluate)
    task = "mattar/Spread-2-v0"
    curve = runs.LearningCurveCallback([task], every=100, n_episodes=2, seed=100_000)
    curve.model = None  # fake_evaluate needs none
    for n_steps in (0, 100, 200):
        curve.num_timesteps = n_steps
        curve._record()
    assert len(set(seeds)) == 3 and 100_000 not in seeds
    resumed = runs.LearningCurveCallback([task], every=100, n_episodes=2, seed=100_000)
    resumed.load_state({**curve.state_dict(), "steps": [0, 100], "success": {task: [1.0, 1.0]}})
    resumed.model, resumed.num_timesteps = None, 200
    resumed._record()
    assert seeds[-1] == seeds[2]  # the third point plays the same episodes, interrupted or not
