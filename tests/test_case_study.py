"""The paper's case study (``examples/case_study.py``): zero-shot transfer to a Navigation goal between sources.

The default-suite test trains the demo's settings on two opposite source goals at a small budget and transfers to a
goal next to one of them: mu's top source must be that neighbour and the transferred policy must reach the goal, which
a transfer that put its weight on the other source, or a policy that ignored z, would not. The slow tests run the demo
itself at its ``--quick`` budget (one 60k-step training, about 5 min on one idle core, per seed).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest

from sb3_mattar import MATTAR
from sb3_mattar.envs import make_parallel_env

CASE_STUDY = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "case_study.py")


def case_study_module():
    spec = importlib.util.spec_from_file_location("case_study", CASE_STUDY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_demo_settings_transfer_to_a_goal_next_to_a_source():
    case_study = case_study_module()
    north, south = "mattar/Navigation-0-v0", "mattar/Navigation-4-v0"  # (2, 7) and (12, 7)
    # the demo's learner and transfer settings, with the budget (and epsilon's decay with it) cut for two goals
    kwargs = dict(case_study.TRAIN_KWARGS, exploration_steps=2_000, phase1_kwargs={"steps": 2_000, "updates": 200})
    model = MATTAR("PINPolicy", [north, south], seed=0, **kwargs)
    model.learn(6_000)
    assert model.evaluate(south, n_episodes=1)["success_rate"] == 1.0  # else the test below says nothing

    goal = make_parallel_env("mattar/Navigation-v0", goal=(12, 8))  # one cell east of the south source
    rep = model.adapt(goal, steps=2_000, seed=0)
    assert rep.top(1)[0][0] == south, rep.weights
    assert model.evaluate(goal, n_episodes=1)["success_rate"] == 1.0, rep.weights
    # the same policy driven by the north source's z misses it: success above came from the inferred z
    assert model.evaluate(goal, n_episodes=1, z=model.task_z(north))["success_rate"] == 0.0


def run_demo(tmp_path, seed: int, *flags: str) -> dict:
    command = [sys.executable, CASE_STUDY, "--quick", "--seed", str(seed), "--no-progress", "--out", str(tmp_path), *flags]
    subprocess.run(command, check=True, capture_output=True)
    return json.loads((tmp_path / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_demo_transfers_to_unseen_goal_3(tmp_path, seed):
    summary = run_demo(tmp_path, seed)
    assert summary["seed"] == seed
    assert all(v == 1.0 for v in summary["source_success"].values()), summary["source_success"]
    assert summary["zero_shot"]["MATTAR"] >= 0.9, summary["weights"]
    top_two = sorted(summary["weights"], key=summary["weights"].get, reverse=True)[:2]
    assert set(top_two) == set(summary["nearest_sources"]), summary["weights"]
    for path in ("weights.png", "source_errors.png", "trajectories.png"):
        assert (tmp_path / path).stat().st_size > 0


@pytest.mark.slow
def test_demo_beats_both_ablations(tmp_path):
    zero_shot = run_demo(tmp_path, 0, "--ablations")["zero_shot"]
    assert zero_shot["MATTAR"] > max(zero_shot["w/o task rep."], zero_shot["0 task rep."]), zero_shot
