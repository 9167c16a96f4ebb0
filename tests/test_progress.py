"""Progress off a terminal: plain lines, the first, one every few seconds and the last, never a cut bar."""

from __future__ import annotations

import io

from sb3_mattar import MATTAR
from sb3_mattar.common.progress import ProgressLines, progress
from tests._settings import FAST


def test_lines_come_at_the_start_at_the_interval_and_at_the_end(monkeypatch):
    clock = iter(range(0, 1000))
    monkeypatch.setattr("sb3_mattar.common.progress.time.perf_counter", lambda: float(next(clock)))
    out = io.StringIO()
    lines = ProgressLines(100, "steps", interval_s=10.0, stream=out)  # the clock moves 1 s per reading
    for _ in range(100):
        lines.update(1)
    lines.set_postfix_str("loss 0.5")
    lines.update(5)  # past the total: one more line only at close
    lines.close()
    printed = out.getvalue().splitlines()
    assert printed[0].startswith("steps: 1/100 (1%)")
    assert printed[-2].startswith("steps: 100/100 (100%)") and printed[-1].startswith("steps: 105/100")
    assert printed[-1].endswith("loss 0.5")
    assert 10 <= len(printed) <= 14  # 100 readings 1 s apart, a line every 10 s
    assert all("━" not in line for line in printed)


def test_a_file_gets_lines_from_learn_and_adapt(capsys):
    assert progress(10, enabled=False, desc="x") is None
    model = MATTAR("PINPolicy", ["mattar/Spread-2-v0"], **FAST)
    model.learn(300, progress_bar=True)
    model.adapt("mattar/Spread-3-v0", steps=200, n_updates=3, progress_bar=True)
    out = capsys.readouterr().out
    assert "env steps (all tasks): " in out and "/300 (100%)" in out
    assert "random-policy steps on mattar/Spread-3-v0: 200/200 (100%)" in out
    assert "transfer: inferring mu: 3/3 (100%)" in out
