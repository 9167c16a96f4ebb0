"""The SMAX families through the benchmark: a CI smoke test of each at the tiny profile, and the paper's SMAC figures.

The smoke tests run ``python -m sb3_mattar.benchmark transfer`` in a subprocess, so JAX's settings are
their own whatever ran before in this process. Most of a tiny SMAX run is JAX compiling each map's
jitted step (10-20 s per map and batch size on a CPU), so the test keeps to one batch size (2 copies
everywhere), compiles with XLA's optimisation level 0 (a third of the compile time; the step runs
slower, which a smoke test does not notice) and keeps JAX's persistent compilation cache in pytest's
cache folder, so a rerun compiles nothing. Budgets are cut below the tiny profile's: the test checks
the plumbing, not learning.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys

import pytest
from test_benchmark import check_transfer_outputs, fake_transfer_run, stored_results, table_rows

from sb3_mattar.benchmark import resolve_config, throughput, transfer_benchmark
from sb3_mattar.benchmark.paper import PAPER_SOURCES, PAPER_TRANSFER, PAPER_WEIGHTS, paper_cell, paper_weight
from sb3_mattar.benchmark.profiles import FAMILIES, paper_key, task_label
from sb3_mattar.benchmark.tables import collection_table, paper_weights_lines, weights_table
from sb3_mattar.benchmark.throughput import CollectionTimer, vec_env_name

needs_jaxmarl = pytest.mark.skipif(importlib.util.find_spec("jaxmarl") is None, reason="needs pip install 'sb3_mattar[smax]'")

SMOKE_KWARGS = {
    "n_envs": 2,
    "phase1_kwargs": {"steps": 200, "updates": 5, "batch_size": 32},
    "transfer_kwargs": {"updates": 5},
}
SMOKE_ARGS = [
    "--profile", "tiny", "--timesteps", "600", "--adapt-steps", "200", "--eval-episodes", "2", "--curve-every", "300",
    "--model-kwargs", json.dumps(SMOKE_KWARGS), "--no-progress",
]  # fmt: skip


def _jax_env(request: pytest.FixtureRequest, tmp_path) -> dict[str, str]:
    cache_plugin = getattr(request.config, "cache", None)  # absent under -p no:cacheprovider
    cache = cache_plugin.mkdir("sb3_mattar_jax") if cache_plugin is not None else tmp_path / "jax"
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    env["XLA_FLAGS"] = " ".join([env.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]).strip()
    return {**env, "OMP_NUM_THREADS": "1"}


@needs_jaxmarl
# the stalker/zealot family runs the same code as the marines' (slow: another three minutes of JIT and training)
@pytest.mark.parametrize(
    ("family", "unseen"), [("smax-marines", ["4m"]), pytest.param("smax-sz", None, marks=pytest.mark.slow)]
)
def test_smax_family_tiny_end_to_end(family, unseen, request, tmp_path):
    """Train, adapt, evaluate and report a SMAX family; every column, the paper's cells and the throughput."""
    out = str(tmp_path / family)
    args = [sys.executable, "-m", "sb3_mattar.benchmark", "transfer", "--family", family, "--out", out, *SMOKE_ARGS]
    proc = subprocess.run(
        args + (["--unseen", *unseen] if unseen else []), env=_jax_env(request, tmp_path), capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(os.path.join(out, "config.json")) as f:
        config = json.load(f)
    fam = FAMILIES[family]
    assert config["sources"] == [fam.env_id(s) for s in fam.sources[:2]]
    assert config["unseen"] == [fam.env_id(u) for u in (unseen or fam.unseen[:1])]
    check_transfer_outputs(out, config)  # every cell parses as ours / paper and matches the runs

    with open(os.path.join(out, "report.md")) as f:
        report = f.read()
    assert PAPER_SOURCES[family] in report and "StarCraft II" in report
    header = report.split("## Zero-shot success rate")[1].split("\n## ")[0]
    assert [task_label(t) for t in config["sources"] + config["unseen"]] == [
        c.strip() for c in [line for line in header.splitlines() if line.startswith("|")][2].strip("|").split("|")[1:]
    ]
    rows = table_rows(report)
    # SMAC has a figure for every column of both series
    assert all(cell.count("±") == 2 for cells in rows.values() for cell in cells), rows
    assert "TeamVecEnv[SMAXCore]" in report.split("## Collection throughput")[1]

    results = stored_results(out)
    assert {r["spec"]["method"] for r in results} == {"mattar", "no_task_rep"}
    for result in results:
        figures = result["figures"]
        throughput = figures["throughput"]
        # collection ran on the batched JAX core: one jitted, vmapped SMAX step per vectorised step
        assert throughput["vec_env"] == dict.fromkeys(config["sources"], "TeamVecEnv[SMAXCore]")
        assert throughput["n_envs"] == 2
        assert throughput["collect"]["env_steps"] == figures["num_timesteps"] >= config["timesteps"]
        assert throughput["collect"]["env_steps_per_s"] > 0 and throughput["collect_steady"]["env_steps_per_s"] > 0
        assert throughput["train_env_steps_per_s"] > 0
        assert set(throughput["per_task"]) == set(config["sources"])
        for key, per_task in figures["eval"].items():
            assert set(per_task) == set(config["sources"] + config["unseen"]), key
    with open(os.path.join(out, "results.json")) as f:
        data = json.load(f)
    assert data["paper"]["transfer"] == json.loads(json.dumps(PAPER_TRANSFER[family]))
    assert data["paper"]["weights"] == PAPER_WEIGHTS[family]
    mu_block = report.split("## Learned mu per unseen task (MATTAR")[1].split("\n## ")[0]
    assert "Paper (Table 6, StarCraft II, over its" in mu_block
    assert " / 0." not in mu_block  # two of the paper's sources: its shares do not compare


def test_smax_report_with_the_papers_sources_reads_table6(tmp_path):
    """With the paper's four marine sources, Table 6's 4m and 10m_vs_12m columns read ours / paper (fake runs)."""
    out = str(tmp_path / "marines")
    config = resolve_config(
        "smax-marines", "tiny", sources=list(FAMILIES["smax-marines"].sources), unseen=["4m", "10m_vs_12m"]
    )
    transfer_benchmark(out, config, run_fn=fake_transfer_run, progress=False)
    check_transfer_outputs(out, config)
    with open(os.path.join(out, "report.md")) as f:
        report = f.read()
    mu_block = report.split("## Learned mu per unseen task (MATTAR")[1].split("\n## ")[0]
    assert re.search(r"\| 5m \| \d\.\d\d ± \d\.\d\d / 0\.61 \| \d\.\d\d ± \d\.\d\d / 0\.43 \|", mu_block), mu_block
    assert re.search(r"\| 10m_vs_11m \| [^|]+ / 0\.12 \| [^|]+ / 0\.43 \|", mu_block), mu_block
    # the ablation rows have no Table 6: only MATTAR's model reads ours / paper
    zero = report.split("## Learned mu per unseen task (0 task rep.")
    assert len(zero) == 1 or " / 0." not in zero[1].split("\n## ")[0]


# -- no JAX needed ---------------------------------------------------------------------------------


def test_paper_smac_tables_cover_the_families():
    for family in ("smax-marines", "smax-sz"):
        fam = FAMILIES[family]
        for label in ("MATTAR", "w/o task rep.", "0 task rep."):
            for task in (*fam.sources, *fam.unseen):
                assert paper_cell(family, label, paper_key(fam.env_id(task))) is not None, (family, label, task)
    assert paper_cell("smax-sz", "MATTAR", "1s8z") == (0.79, 0.09)  # the paper's text: 79% of 1s8z's games
    assert paper_cell("smax-marines", "MATTAR", "10m_vs_12m") == (0.07, 0.01)
    assert paper_cell("spread", "MATTAR", paper_key("mattar/Spread-5-v0")) == (0.75, 0.12)
    assert paper_cell("smax-marines", "MATTAR", None) is None and paper_cell("navigation", "MATTAR", "3") is None
    # Section 4.1: 5m takes 61% on 4m; 5m and 10m_vs_11m share 86% on 10m_vs_12m
    assert paper_weight("smax-marines", "4m", "5m") == 0.61
    shares = PAPER_WEIGHTS["smax-marines"]["10m_vs_12m"]
    assert shares["5m"] == shares["10m_vs_11m"] and shares["5m"] + shares["10m_vs_11m"] == pytest.approx(0.86)
    assert all(sum(mu.values()) == pytest.approx(1.0, abs=0.011) for w in PAPER_WEIGHTS.values() for mu in w.values())
    assert paper_weights_lines("spread") == []


def test_weights_table_reads_ours_over_paper():
    sources = ["mattar/SMAX-5m-v0", "mattar/SMAX-5m_vs_6m-v0"]
    cell = {"mean": 0.5, "std": 0.1}
    per_unseen = {"mattar/SMAX-4m-v0": dict.fromkeys(sources, cell), "mattar/SMAX-3m-v0": dict.fromkeys(sources, cell)}
    table = weights_table(per_unseen, sources, paper=PAPER_WEIGHTS["smax-marines"])
    assert "| 5m | 0.50 ± 0.10 / 0.61 | 0.50 ± 0.10 |" in table
    assert "| 5m_vs_6m | 0.50 ± 0.10 / 0.13 | 0.50 ± 0.10 |" in table


class _Runner:
    def __init__(self, task_id: str) -> None:
        self.info = type("Info", (), {"task_id": task_id})()


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now


def test_collection_timer_counts_rollouts_per_task_and_leaves_out_the_first(monkeypatch):
    clock, curve = _Clock(), type("Curve", (), {"eval_time_s": 0.0})()
    monkeypatch.setattr(throughput, "time", clock)
    timer = CollectionTimer(curve)
    timer.num_timesteps = 0
    for k, task in enumerate(["a", "b", "a", "a"]):
        timer.on_rollout_start()
        timer.num_timesteps += 10 * (k + 1)
        clock.now += 102.0
        curve.eval_time_s += 100.0  # an evaluation inside the rollout is not collection time
        timer.locals = {"runner": _Runner(task)}
        timer.on_rollout_end()
        clock.now += 50.0  # updates between rollouts are not either
    assert timer.tasks == {"a": [80, 6.0, 3], "b": [20, 2.0, 1]} and timer.steady == {"a": [70, 4.0, 2]}
    resumed = CollectionTimer()
    resumed.load_state(json.loads(json.dumps(timer.state_dict())))
    assert resumed.tasks == timer.tasks and resumed.steady == timer.steady


def test_vec_env_name_and_collection_table():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_mattar.common.vec_env import make_team_vec_env

    assert vec_env_name(make_team_vec_env("mattar/Spread-2-v0", n_envs=2)) == "TeamVecEnv[SpreadCore]"
    assert vec_env_name(make_team_vec_env("mattar/Spread-2-v0", n_envs=2, vec_env_cls=DummyVecEnv)) == "DummyVecEnv"
    totals = {"env_steps": 100, "seconds": 0.1, "env_steps_per_s": 1000.0}
    throughput = {
        "vec_env": {"t": "TeamVecEnv[SMAXCore]"},
        "n_envs": 8,
        "collect": totals,
        "collect_steady": {**totals, "env_steps_per_s": 1200.0},
        "train_env_steps_per_s": 250.0,
    }
    summary = {"mattar": {"label": "MATTAR", "training": [{"seed": 0, "throughput": throughput}, {"seed": 1}]}}
    table = collection_table(summary)
    assert "| MATTAR | 0 | TeamVecEnv[SMAXCore] (8) | 1,200 collecting (1,000), 250 per training second |" in table
    assert collection_table({"x": {"label": "x", "training": [{"seed": 0}]}}) == "n/a"
