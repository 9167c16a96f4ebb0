"""The commands docs/results.md gives for its committed fine-tuning grids resolve to those grids' runs.

A default that changes under a documented command (e.g. ``--finetune-eps``) would make it rerun every run, or
worse, report runs made under other settings: the committed ``*_result.json`` specs must be what it resolves to.
"""

from __future__ import annotations

import json
import os
import pathlib
import shlex

import pytest

from sb3_mattar.benchmark import suite
from sb3_mattar.benchmark.cli import main
from sb3_mattar.benchmark.runs import CHECKPOINT_ENV
from sb3_mattar.benchmark.spec import RunSpec
from sb3_mattar.benchmark.suite import finetune_specs

ROOT = pathlib.Path(__file__).resolve().parents[1]
PREFIX = "python -m sb3_mattar.benchmark finetune "


class _Resolved(Exception):
    """Raised in place of running the grid: the test only wants its configuration."""


def _documented_configs(monkeypatch) -> dict[str, dict]:
    configs = {}

    def capture(out, config, **_):
        configs[out] = config
        raise _Resolved

    monkeypatch.setattr(suite, "finetune_benchmark", capture)
    monkeypatch.setenv(CHECKPOINT_ENV, "600")  # main() sets it for its workers; restored afterwards
    with open(ROOT / "docs" / "results.md") as f:
        lines = [line.strip() for line in f if line.startswith(PREFIX)]
    for line in lines:
        with pytest.raises(_Resolved):
            main(shlex.split(line)[3:])
    return configs


def test_documented_finetune_commands_resolve_to_the_committed_runs(monkeypatch):
    checked = 0
    for out, config in _documented_configs(monkeypatch).items():
        folder = ROOT / "docs" / "results" / os.path.basename(out)
        results = [json.loads(path.read_text()) for path in sorted(folder.glob("*_result.json"))]
        z_by_seed = {r["spec"]["seed"]: r["figures"]["task_rep"]["z"] for r in results if r["spec"]["method"] == "finetune"}
        specs = finetune_specs(config) + (finetune_specs(config, z_by_seed) if z_by_seed else [])
        by_name = {spec.name: spec.to_dict() for spec in specs}
        for result in results:
            name = RunSpec(**result["spec"]).name
            assert result["spec"] == by_name[name], f"{folder.name}/{name}: the documented command resolves to another run"
            checked += 1
    assert checked >= 30  # Spread-6, Spread-8, Gather-15 (9 runs each) and Gather-15 at 0.05 (3)
