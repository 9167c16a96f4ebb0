"""The paper's case study end to end (slow: three 60k-step trainings, about 8 min on 2 cores).

Runs ``examples/case_study.py --quick --ablations`` with the seed the README quotes and checks the
issue's acceptance rule on its ``summary.json``: mu's two largest weights are on the two source goals
nearest the unseen goal and hold >= 0.7 together, the forward model's error under the unseen z is
lowest on those two sources, and zero-shot success is >= 0.8 and above both ablations.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

CASE_STUDY = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "case_study.py")


@pytest.mark.slow
def test_case_study_quick_meets_the_acceptance_rule(tmp_path):
    command = [sys.executable, CASE_STUDY, "--quick", "--ablations", "--seed", "0", "--out", str(tmp_path)]
    subprocess.run(command, check=True, capture_output=True)
    summary = json.loads((tmp_path / "summary.json").read_text())
    nearest = set(summary["nearest_sources"])

    top_two = sorted(summary["weights"], key=summary["weights"].get, reverse=True)[:2]
    assert set(top_two) == nearest, summary["weights"]
    assert sum(summary["weights"][s] for s in top_two) >= 0.7, summary["weights"]

    lowest_two = sorted(summary["source_errors"], key=summary["source_errors"].get)[:2]
    assert set(lowest_two) == nearest, summary["source_errors"]

    zero_shot = summary["zero_shot"]
    assert zero_shot["MATTAR"] >= 0.8, zero_shot
    assert zero_shot["MATTAR"] > max(zero_shot["w/o task rep."], zero_shot["0 task rep."]), zero_shot
    for path in ("weights.png", "source_errors.png", "trajectories.png"):
        assert (tmp_path / path).stat().st_size > 0
