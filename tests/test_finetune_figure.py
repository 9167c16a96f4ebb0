"""``python -m sb3_mattar.benchmark figure``: one panel per fine-tuning grid, from a grid folder or its committed copies."""

from __future__ import annotations

import glob
import os
import shutil

import numpy as np
import pytest
from test_benchmark import fake_finetune_run

from sb3_mattar.benchmark import resolve_config
from sb3_mattar.benchmark.cli import main
from sb3_mattar.benchmark.plots import finetune_panel
from sb3_mattar.benchmark.suite import finetune_benchmark


def test_a_panel_per_grid_from_either_layout_and_the_last_point_is_the_seed_mean(tmp_path, capsys):
    grid = str(tmp_path / "grid")
    config = {**resolve_config("spread", "tiny", seeds=2, command="test"), "init_from": None}
    data = finetune_benchmark(grid, config, run_fn=fake_finetune_run, progress=False)
    copies = tmp_path / "copies"  # as committed under docs/results/: <run>_result.json, flat
    copies.mkdir()
    for path in glob.glob(os.path.join(grid, "runs", "*", "result.json")):
        shutil.copy(path, copies / f"{os.path.basename(os.path.dirname(path))}_result.json")

    out = str(tmp_path / "figure4.png")
    main(["figure", grid, str(copies), "--out", out])
    assert os.path.getsize(out) > 1000
    lines = capsys.readouterr().out.splitlines()
    rows = [line for line in lines if "|" in line]
    assert len(rows) == 2 * 3  # two panels, three variants each
    target = config["unseen"][0]
    for run_key, label in (("finetune", "MATTAR fine-tuning"), ("scratch_rep", "Learn from scratch w/ repr.")):
        last = np.mean([r["figures"]["curve"]["success"][target][-1] for r in data["runs"] if r["spec"]["method"] == run_key])
        for row in rows:
            if label in row:
                assert "2 seed(s)" in row
                assert row.split("|")[4].strip().endswith(f"{last:.2f}")


def test_a_folder_without_finished_runs_is_a_message(tmp_path):
    with pytest.raises(SystemExit):
        main(["figure", str(tmp_path), "--out", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit):  # a title per folder or none
        main(["figure", str(tmp_path), str(tmp_path), "--titles", "one", "--out", str(tmp_path / "x.png")])
    assert not os.path.exists(tmp_path / "x.png")


def test_grids_joined_by_a_plus_share_one_panel_and_their_common_runs_are_drawn_once(tmp_path, capsys):
    config = {**resolve_config("spread", "tiny", seeds=2, command="test"), "init_from": None}
    first, second = str(tmp_path / "eps_initial"), str(tmp_path / "eps_005")
    finetune_benchmark(first, config, run_fn=fake_finetune_run, progress=False)
    finetune_benchmark(second, {**config, "finetune_eps": 0.05}, run_fn=fake_finetune_run, progress=False)
    title, curves, _ = finetune_panel(f"{first}+{second}")
    assert list(curves) == [
        "MATTAR fine-tuning (initial epsilon)",
        "Learn from scratch w/o repr.",
        "Learn from scratch w/ repr.",
        "MATTAR fine-tuning (epsilon 0.05)",
    ]
    assert all(len(seeds) == 2 for seeds in curves.values())  # the from-scratch runs of both grids, once
    out = str(tmp_path / "joined.png")
    main(["figure", f"{first}+{second}", "--out", out])
    assert os.path.getsize(out) > 1000 and len([line for line in capsys.readouterr().out.splitlines() if "|" in line]) == 4
    other = str(tmp_path / "other_target")
    finetune_benchmark(other, {**config, "unseen": ["mattar/Spread-5-v0"]}, run_fn=fake_finetune_run, progress=False)
    with pytest.raises(ValueError, match="different targets"):
        finetune_panel(f"{first}+{other}")
