"""rl-zoo integration: the launcher's train / enjoy / adapt / optimize, and every YAML key builds its model."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import yaml

from sb3_mattar import MATTAR

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "zoo_configs").glob("*.yml"))
# keys rl-zoo consumes itself; the rest goes to MATTAR's constructor
ZOO_KEYS = {"n_timesteps", "n_envs", "monitor_kwargs", "policy", "env_wrapper", "callback", "normalize", "frame_stack"}
# buffer_size: the sampler may choose batch_size up to 64, and a buffer must hold a batch
TINY = (
    "phase1_kwargs:dict(steps=300,updates=5) transfer_kwargs:dict(updates=5) buffer_size:64 batch_size:4 n_envs:2 "
    "target_update_interval:10"
)

pytest.importorskip("rl_zoo3")


def zoo(*args: str, cwd: pathlib.Path, timeout: int = 600) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "sb3_mattar.zoo", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"{' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def test_train_enjoy_adapt(tmp_path):
    conf = tmp_path / "tiny.yml"
    conf.write_text(
        yaml.safe_dump(
            {
                "mattar/Spread-2-v0": {
                    "policy": "PINPolicy",
                    "n_timesteps": 400,
                    "n_envs": 2,
                    "monitor_kwargs": "dict(info_keywords=('is_success',))",
                    "sources": ["mattar/Spread-3-v0"],
                }
            }
        )
    )
    out = zoo(
        "train", "--algo", "mattar", "--env", "mattar/Spread-2-v0", "-conf", str(conf), "--seed", "0",
        "--eval-freq", "40", "--eval-episodes", "2", "-params", *TINY.split(), cwd=tmp_path,
    )  # fmt: skip
    run = tmp_path / "logs" / "mattar" / "mattar-Spread-2-v0_1"
    model_path = run / "mattar-Spread-2-v0.zip"
    for name in ("mattar-Spread-2-v0.zip", "best_model.zip", "evaluations.npz", "0.monitor.csv"):
        assert (run / name).is_file(), f"{name} missing; train printed:\n{out[-2000:]}"
    assert (run / "mattar-Spread-2-v0" / "config.yml").is_file()
    evaluations = np.load(run / "evaluations.npz")
    assert evaluations["timesteps"].size >= 1 and "successes" in evaluations.files
    # rl-zoo's own plotting script aggregates the success rate from evaluations.npz
    plots = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.cli", "all_plots", "-a", "mattar", "-e", "mattar-Spread-2-v0", "-f", "logs/",
         "-k", "successes", "--no-display", "-o", "success_table"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert plots.returncode == 0 and "mattar-Spread-2-v0" in plots.stdout, plots.stdout + plots.stderr
    assert (tmp_path / "success_table.pkl").is_file()
    model = MATTAR.load(model_path)
    assert model.source_task_ids == ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]
    # loading for enjoy must not allocate the training buffers
    assert model.training_task_ids == []

    out = zoo(
        "enjoy", "--algo", "mattar", "--env", "mattar/Spread-2-v0", "-f", "logs/", "-n", "60", "--no-render", cwd=tmp_path
    )  # fmt: skip
    assert "Episode" in out or "Success rate" in out, out[-2000:]

    out = zoo(
        "adapt", "--model", str(model_path), "--env", "mattar/Spread-4-v0", "--steps", "300", "--eval-episodes", "2",
        cwd=tmp_path,
    )  # fmt: skip
    adapted = run / "adapted_mattar-Spread-4-v0.zip"
    assert adapted.is_file(), out
    summary = json.loads((run / "adapted_mattar-Spread-4-v0.json").read_text())
    assert sum(summary["weights"].values()) == pytest.approx(1.0, abs=1e-4)
    assert "success_rate" in summary["zero_shot"]
    reloaded = MATTAR.load(adapted)
    assert reloaded.get_task_representation("mattar/Spread-4-v0").weights == pytest.approx(summary["weights"])


def test_optimize_resumes_a_journal_study(tmp_path):
    optuna = pytest.importorskip("optuna")
    storage = tmp_path / "study.log"
    args = [
        "optimize", "--algo", "mattar", "--env", "mattar/Spread-2-v0", "-conf", str(ROOT / "zoo_configs" / "mattar.yml"),
        "-n", "100", "--n-trials", "2", "--storage", str(storage), "--study-name", "tiny", "--n-evaluations", "1",
        "--eval-episodes", "1", "--sampler", "random", "--pruner", "none", "-params", *TINY.split(),
    ]  # fmt: skip
    zoo(*args, cwd=tmp_path)
    journal = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    assert len(optuna.load_study(study_name="tiny", storage=journal).trials) == 2
    zoo(*args, cwd=tmp_path)
    trials = optuna.load_study(study_name="tiny", storage=journal).trials
    assert len(trials) == 4
    assert {"learning_rate", "task_rep_dim", "lambda_h"} <= set(trials[-1].params)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.name)
def test_every_config_key_builds_its_model(config):
    hyperparams = yaml.safe_load(config.read_text())
    assert "default" in hyperparams
    for env_id, params in hyperparams.items():
        if env_id == "default":
            continue
        kwargs = {k: v for k, v in params.items() if k not in ZOO_KEYS}
        # small buffers (the smallest that holds a batch): the test checks construction, not memory
        kwargs.update(buffer_size=kwargs.get("batch_size", 32), n_envs=1)
        model = MATTAR(params["policy"], env_id, **kwargs)
        assert model.source_task_ids[0] == env_id
        assert len(model.source_task_ids) == 1 + len(params.get("sources", []))
        assert model.use_task_rep == params.get("use_task_rep", True)
        assert model.task_rep == params.get("task_rep", "learned")


def test_launcher_help_and_bad_command():
    proc = subprocess.run([sys.executable, "-m", "sb3_mattar.zoo", "fly"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "train,enjoy,optimize,adapt" in proc.stdout


def test_train_help_says_what_mattar_adds_before_rl_zoos_help():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "sb3_mattar.zoo", "train", "--help"], capture_output=True, text=True, timeout=120, env=env
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    ours, _, theirs = proc.stdout.partition("usage: sb3_mattar.zoo train")
    for words in ("source tasks", "`sources`", "YAML keys", "phase1_kwargs", "phase 1", "counts the policy's steps only"):
        assert words in ours, words
    assert "--algo" in theirs and "mattar" in theirs, "rl-zoo's own help must follow"
