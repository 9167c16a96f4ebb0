"""The env benchmark runs and writes its JSON (slow: it measures for a few seconds)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

BENCHMARK = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "env_throughput.py")


@pytest.mark.slow
def test_env_throughput_benchmark_writes_results(tmp_path):
    out = tmp_path / "env_throughput.json"
    subprocess.run([sys.executable, BENCHMARK, "--seconds", "0.05", "--out", str(out)], check=True, capture_output=True)
    record = json.loads(out.read_text())
    assert set(record["results"]) == {"Spread-4", "Spread-9", "Gather-15", "Navigation", "MPESpread-3", "mpe2 N=3", "mpe2 N=9"}
    for figures in record["results"].values():
        assert set(figures) == {"pettingzoo", "team_env", "vec8", "dummy8"}
        assert all(value > 0 for value in figures.values())
    # batching must pay off on our numpy families
    assert record["results"]["Spread-9"]["vec8"] > 2 * record["results"]["Spread-9"]["team_env"]
