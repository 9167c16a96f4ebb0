"""``benchmark status``: each run's state read from its folder's small files, safe while the grid runs."""

from __future__ import annotations

import os

import pytest

from sb3_mattar.benchmark.cli import main
from sb3_mattar.benchmark.runs import CHECKPOINT_FILE, PROGRESS_FILE, TRAINED_FILE
from sb3_mattar.benchmark.spec import RESULT_FILE, run_dir, write_json
from sb3_mattar.benchmark.status import format_status, grid_status
from sb3_mattar.benchmark.suite import CONFIG_FILE, resolve_config, transfer_specs
from sb3_mattar.mattar.mattar import MATTAR


def _grid(tmp_path) -> tuple[str, dict, list]:
    out = str(tmp_path / "grid")
    config = resolve_config("spread", "tiny", seeds=2, sources=["2", "3"], unseen=["4"], max_train_s=600.0)
    write_json(os.path.join(out, CONFIG_FILE), config)
    return out, config, transfer_specs(config)


def test_status_reads_every_state_of_a_run(tmp_path):
    out, _, specs = _grid(tmp_path)
    by_name = {spec.name: spec for spec in specs}
    finished, adapting, training = by_name["mattar_seed0"], by_name["mattar_seed1"], by_name["no_task_rep_seed0"]
    write_json(
        os.path.join(run_dir(out, finished), RESULT_FILE), {"complete": True, "spec": finished.to_dict(), "wall_time_s": 12.0}
    )
    curve = {"steps": [0, 500], "success": {"mattar/Spread-2-v0": [0.0, 0.75], "mattar/Spread-3-v0": [0.0, 0.25]}}
    trained = {
        "spec": adapting.to_dict(),
        "num_timesteps": 900,
        "timing_s": {"policy_train": 120.0},
        "resumes": 1,
        "curve": curve,
    }
    write_json(os.path.join(run_dir(out, adapting), TRAINED_FILE), trained)
    # a run in training: a real checkpoint (its spec and clock in the extra) and a newer progress file
    folder = run_dir(out, training)
    model = MATTAR(
        "PINPolicy", list(training.sources), seed=0, n_envs=1, batch_size=2, phase1_kwargs={"steps": 64, "updates": 1}
    )
    model.learn(100)
    extra = {"spec": training.to_dict(), "policy_train_s": 300.0, "resumes": 2, "curve": curve}
    os.makedirs(folder)
    model.save_checkpoint(os.path.join(folder, CHECKPOINT_FILE), extra=extra)
    write_json(os.path.join(folder, PROGRESS_FILE), {"steps": 700, "total": training.timesteps})
    # and a checkpoint of another spec, set aside by a rerun
    os.replace(os.path.join(folder, CHECKPOINT_FILE), os.path.join(folder, "checkpoint.stale-20261217-101010.zip"))
    model.save_checkpoint(os.path.join(folder, CHECKPOINT_FILE), extra=extra)

    rows = {row["name"]: row for row in grid_status(out)["runs"]}
    assert set(rows) == set(by_name)
    assert rows["mattar_seed0"]["state"] == "finished"
    assert rows["mattar_seed1"]["state"] == "adapting"
    assert rows["mattar_seed1"]["steps"] == 900 and rows["mattar_seed1"]["policy_train_s"] == 120.0
    assert rows["mattar_seed1"]["last_point"] == {
        "steps": 500,
        "success": {"mattar/Spread-2-v0": 0.75, "mattar/Spread-3-v0": 0.25},
    }
    row = rows["no_task_rep_seed0"]
    assert row["state"] == "training" and row["steps"] == 700 and row["policy_train_s"] == 300.0 and row["resumes"] == 2
    assert row["max_train_s"] == 600.0 and 0 <= row["checkpoint_age_s"] < 600
    assert row["stale"] == ["checkpoint.stale-20261217-101010.zip"]
    assert rows["no_task_rep_seed1"]["state"] == "not started"
    # a run before its first checkpoint (fine-tuning): its own budget and its curve so far, from the progress file
    started = run_dir(out, by_name["no_task_rep_seed1"])
    write_json(os.path.join(started, PROGRESS_FILE), {"steps": 30_000, "total": 100_000, "curve": curve})
    row = {row["name"]: row for row in grid_status(out)["runs"]}["no_task_rep_seed1"]
    assert row["state"] == "started" and (row["steps"], row["total"]) == (30_000, 100_000)
    assert row["last_point"]["success"] == {"mattar/Spread-2-v0": 0.75, "mattar/Spread-3-v0": 0.25}
    assert "| no_task_rep_seed1 | started | 30k / 100k (0 min ago) |" in format_status(grid_status(out))
    os.remove(os.path.join(started, PROGRESS_FILE))

    text = format_status(grid_status(out))
    assert "1 finished, 1 adapting, 1 training, 1 not started" in text
    assert "| no_task_rep_seed0 | training | 700 / " in text and "| 5 min / 10 min | 2 |" in text
    assert "| mattar_seed0 | finished | - |" in text and "| adapting | 900 / " in text and "@500: 2 0.75, 3 0.25" in text
    assert "checkpoint.stale-20261217-101010.zip is a checkpoint of another spec" in text


def test_status_of_a_grid_with_a_budget_per_task(tmp_path):
    """With a budget per source task (no cap in all) a run's total is the sources' budgets together, and each
    source's own steps are shown against its budget."""
    out = str(tmp_path / "grid")
    config = resolve_config("spread", "tiny", sources=["2", "3"], unseen=["4"], timesteps_per_task=1_500)
    write_json(os.path.join(out, CONFIG_FILE), config)
    specs = {spec.name: spec for spec in transfer_specs(config)}
    rows = {row["name"]: row for row in grid_status(out)["runs"]}
    assert rows["mattar_seed0"]["total"] == 3_000 and rows["mattar_seed0"]["timesteps_per_task"] == 1_500
    task_steps = {"mattar/Spread-2-v0": 1_600, "mattar/Spread-3-v0": 700}
    progress = {"steps": 2_300, "total": 3_000, "task_steps": task_steps}
    write_json(os.path.join(run_dir(out, specs["mattar_seed0"]), PROGRESS_FILE), progress)
    trained = {"spec": specs["no_task_rep_seed0"].to_dict(), "num_timesteps": 3_100, "timing_s": {}, "curve": None}
    trained["task_timesteps"] = {"mattar/Spread-2-v0": 1_550, "mattar/Spread-3-v0": 1_550}
    write_json(os.path.join(run_dir(out, specs["no_task_rep_seed0"]), TRAINED_FILE), trained)
    status = grid_status(out)
    rows = {row["name"]: row for row in status["runs"]}
    assert rows["mattar_seed0"]["task_steps"] == task_steps
    assert rows["no_task_rep_seed0"]["task_steps"] == trained["task_timesteps"]
    text = format_status(status)
    assert "| mattar_seed0 | started | 2300 / 3000; per task 2 1600, 3 700 / 1500 (0 min ago) |" in text
    assert "| no_task_rep_seed0 | adapting | 3100 / 3000; per task 2 1550, 3 1550 / 1500 |" in text


def test_status_flags_a_checkpoint_of_another_spec(tmp_path):
    out, _, specs = _grid(tmp_path)
    folder = run_dir(out, specs[0])
    model = MATTAR(
        "PINPolicy", list(specs[0].sources), seed=0, n_envs=1, batch_size=2, phase1_kwargs={"steps": 64, "updates": 1}
    )
    os.makedirs(folder)
    model.save_checkpoint(os.path.join(folder, CHECKPOINT_FILE), extra={"spec": {**specs[0].to_dict(), "seed": 9}})
    (row,) = [r for r in grid_status(out)["runs"] if r["name"] == specs[0].name]
    assert row["state"] == "training" and "another spec" in row["checkpoint_error"]


def test_status_command(tmp_path, capsys):
    out, _, _ = _grid(tmp_path)
    assert main(["status", "--out", out]) == 0
    assert "4 not started" in capsys.readouterr().out
    assert main(["status", "--out", out, "--json"]) == 0
    assert '"state": "not started"' in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["status", "--out", str(tmp_path / "nothing")])
    assert "not a benchmark output folder" in capsys.readouterr().err
