"""A benchmark run killed mid-training and started again ends as the uninterrupted run does."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from sb3_mattar.benchmark.finetune_runs import finetune_run
from sb3_mattar.benchmark.runs import (
    CHECKPOINT_ENV,
    CHECKPOINT_FILE,
    PROGRESS_FILE,
    TRAINED_FILE,
    WARM_START_ENV,
    WARM_START_FILE,
    checkpoint_interval_s,
    transfer_run,
)
from sb3_mattar.benchmark.spec import RunSpec
from sb3_mattar.mattar.mattar import MATTAR

SPEC = {
    "kind": "transfer",
    "family": "spread",
    "method": "mattar",
    "seed": 0,
    "sources": ["mattar/Spread-2-v0", "mattar/Spread-3-v0"],
    "unseen": ["mattar/Spread-4-v0"],
    "timesteps": 3_000,
    "adapt_steps": 200,
    "eval_episodes": 2,
    "curve_every": 1_000,
    "curve_episodes": 2,
    "model_kwargs": {
        "n_envs": 2,
        "batch_size": 4,
        "buffer_size": 100,
        "exploration_steps": 1_000,
        "target_update_interval": 10,
        "phase1_kwargs": {"steps": 200, "updates": 5, "batch_size": 32},
        "transfer_kwargs": {"updates": 5},
    },
}

_CHILD = """
import json, sys
from sb3_mattar.benchmark.runs import transfer_run
from sb3_mattar.benchmark.spec import RunSpec
transfer_run(RunSpec(**json.loads(sys.argv[1])), sys.argv[2])
"""


def _killed_mid_run(
    child_code: str, spec: RunSpec, folder: str, steps: int = 1_000, file: str = CHECKPOINT_FILE, env: dict | None = None
) -> str:
    """Run ``child_code`` on ``spec`` in a child process, SIGKILL it once its checkpoint ``file`` is ``steps`` steps in.

    :param env: environment variables of the child (default: a full checkpoint at every rollout start).
    :return: the checkpoint's path.
    """
    os.makedirs(folder)
    # a checkpoint at every rollout start: the kill lands between two of them
    env = {**os.environ, **(env or {CHECKPOINT_ENV: "0.001"}), "OMP_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), *sys.path])
    child = subprocess.Popen(
        [sys.executable, "-c", child_code, json.dumps(spec.to_dict()), folder], env=env, stderr=subprocess.PIPE
    )
    checkpoint = os.path.join(folder, file)
    try:
        # the uninterrupted reference runs after the kill: run beside the child, on a loaded machine the
        # child could finish before the parent started watching it
        deadline = time.monotonic() + 300
        while not (os.path.exists(checkpoint) and MATTAR.load_checkpoint(checkpoint).num_timesteps >= steps):
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, f"the child never got {steps} steps into training"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait()
    assert child.returncode == -signal.SIGKILL
    return checkpoint


def _trained(folder) -> dict:
    with open(os.path.join(folder, TRAINED_FILE)) as f:
        return json.load(f)


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch):
    spec = RunSpec(**SPEC)
    killed, reference = str(tmp_path / "killed"), str(tmp_path / "reference")
    checkpoint = _killed_mid_run(_CHILD, spec, killed)
    assert not os.path.exists(os.path.join(killed, TRAINED_FILE)), "killed after training: nothing to resume"
    steps_at_kill = MATTAR.load_checkpoint(checkpoint).num_timesteps
    assert 1_000 <= steps_at_kill < spec.timesteps

    monkeypatch.setenv(CHECKPOINT_ENV, "0.001")
    expected = transfer_run(spec, reference)  # the uninterrupted run

    resumed = transfer_run(spec, killed)
    got, want = _trained(killed), _trained(reference)
    assert got["resumes"] == 1 and want["resumes"] == 0
    for key in ("num_timesteps", "n_updates", "buffer_episodes", "curve"):
        assert got[key] == want[key], key
    assert want["n_updates"] > 0 and sum(want["buffer_episodes"].values()) > 0
    # the collection counters continue from the checkpoint: every phase-2 step counted once
    assert got["throughput"]["collect"]["env_steps"] == want["throughput"]["collect"]["env_steps"] == want["num_timesteps"]
    # the same trained policy: the same mu and the same evaluation
    assert resumed["eval"] == expected["eval"]
    assert resumed["task_reps"] == expected["task_reps"]
    assert not os.path.exists(checkpoint), "the checkpoint (buffers) is removed once the model is saved"


def test_a_run_whose_machine_was_lost_goes_on_from_its_warm_start(tmp_path):
    """Only the small warm start (no buffers) survived: the rerun goes on from its counters and curve, refills the
    buffers from new episodes, ends at the budget and counts the warm start in trained.json."""
    spec = RunSpec(**SPEC)
    folder = str(tmp_path / "run")
    # warm starts at every rollout start, no full checkpoint
    warm = _killed_mid_run(_CHILD, spec, folder, file=WARM_START_FILE, env={CHECKPOINT_ENV: "1e9", WARM_START_ENV: "0.001"})
    assert not os.path.exists(os.path.join(folder, CHECKPOINT_FILE))
    with pytest.warns(UserWarning, match="holds no episode buffers"):
        at_kill = MATTAR.load_checkpoint(warm)
    steps_at_kill, curve_at_kill = at_kill.num_timesteps, at_kill.checkpoint_extra["curve"]
    assert 1_000 <= steps_at_kill < spec.timesteps and curve_at_kill["steps"]

    with pytest.warns(UserWarning, match="holds no episode buffers"):
        transfer_run(spec, folder)
    trained = _trained(folder)
    assert trained["warm_starts"] == 1 and trained["resumes"] == 1
    assert trained["num_timesteps"] >= spec.timesteps
    assert trained["curve"]["steps"][: len(curve_at_kill["steps"])] == curve_at_kill["steps"]
    assert trained["n_updates"] > at_kill._n_updates and sum(trained["buffer_episodes"].values()) > 0
    assert not os.path.exists(warm), "the warm start is removed once the model is saved"


def test_killed_run_with_a_budget_per_task_resumes_to_the_uninterrupted_counts(tmp_path, monkeypatch):
    """Each source's own steps count across the kill: the resumed run ends with the uninterrupted run's steps and
    updates on every task, each within one rollout past its budget."""
    budget = 1_550
    spec = RunSpec(**{**SPEC, "method": "no_task_rep", "unseen": [], "timesteps": None, "timesteps_per_task": budget})
    killed, reference = str(tmp_path / "killed"), str(tmp_path / "reference")
    checkpoint = _killed_mid_run(_CHILD, spec, killed)
    at_kill = MATTAR.load_checkpoint(checkpoint, env=list(spec.sources))
    assert all(0 < n < budget for n in at_kill.task_timesteps.values()), at_kill.task_timesteps

    monkeypatch.setenv(CHECKPOINT_ENV, "0.001")
    transfer_run(spec, reference)  # the uninterrupted run
    resumed = transfer_run(spec, killed)
    got, want = _trained(killed), _trained(reference)
    assert got["resumes"] == 1 and want["resumes"] == 0
    for key in ("task_timesteps", "task_updates", "num_timesteps", "n_updates", "buffer_episodes", "curve"):
        assert got[key] == want[key], key
    rollout = SPEC["model_kwargs"]["n_envs"] * at_kill.get_task(spec.sources[0]).episode_limit
    assert set(want["task_timesteps"]) == set(spec.sources)
    assert all(budget <= n < budget + rollout for n in want["task_timesteps"].values()), want["task_timesteps"]
    assert want["num_timesteps"] == sum(want["task_timesteps"].values()) and min(want["task_updates"].values()) > 0
    assert resumed["task_timesteps"] == got["task_timesteps"] and resumed["task_updates"] == got["task_updates"]
    # the progress file counts towards the sources' budgets together, and shows each task's own steps
    with open(os.path.join(killed, PROGRESS_FILE)) as f:
        progress = json.load(f)
    assert progress["total"] == budget * len(spec.sources) and set(progress["task_steps"]) == set(spec.sources)


def test_checkpoint_of_another_spec_is_not_resumed(tmp_path, monkeypatch):
    monkeypatch.setenv(CHECKPOINT_ENV, "0.001")
    folder = str(tmp_path / "run")
    short = RunSpec(**{**SPEC, "timesteps": 600, "unseen": []})
    model = MATTAR("PINPolicy", short.sources, seed=0, **short.model_kwargs)
    model.learn(300)
    os.makedirs(folder)
    other = {**short.to_dict(), "seed": 5}
    model.save_checkpoint(os.path.join(folder, CHECKPOINT_FILE), extra={"spec": other, "resumes": 0})
    assert MATTAR.read_checkpoint_extra(os.path.join(folder, CHECKPOINT_FILE))["spec"] == other
    with pytest.warns(UserWarning, match=r"another run spec \(differs in: seed\).*kept as"):
        transfer_run(short, folder)
    assert _trained(folder)["resumes"] == 0 and _trained(folder)["num_timesteps"] >= 600
    # nothing lost: the other run's checkpoint is kept under a new name, whole
    (kept,) = [name for name in os.listdir(folder) if name.startswith("checkpoint.stale-")]
    assert MATTAR.load_checkpoint(os.path.join(folder, kept)).num_timesteps == model.num_timesteps
    with pytest.raises(ValueError, match="without run state"):
        MATTAR.read_checkpoint_extra(os.path.join(folder, "model.zip"))


@pytest.mark.parametrize("text", ["0", "-3", "soon"])
def test_checkpoint_interval_must_be_positive_seconds(monkeypatch, text):
    monkeypatch.setenv(CHECKPOINT_ENV, text)
    with pytest.raises(ValueError, match="seconds > 0"):
        checkpoint_interval_s()
    monkeypatch.delenv(CHECKPOINT_ENV)
    assert checkpoint_interval_s() == 600.0


def test_stop_when_solved_ends_training_early(tmp_path, monkeypatch):
    """Every source at the level in two curve points in a row ends the training (here: a stub evaluation
    that reports success 1 from the second point on)."""
    import sb3_mattar.benchmark.runs as runs

    calls = []

    def fake_evaluate(model, task, n_episodes, seed, z=None):
        calls.append(model.num_timesteps)
        return {"success_rate": float(model.num_timesteps > 0), "mean_return": 0.0, "mean_length": 1.0}

    monkeypatch.setattr(runs, "evaluate_task", fake_evaluate)
    spec = RunSpec(**{**SPEC, "method": "no_task_rep", "unseen": [], "timesteps": 20_000, "stop_when_solved": 0.9})
    model, trained = runs.train_on_sources(spec, runs.get_method("no_task_rep"), str(tmp_path))
    steps = trained["curve"]["steps"]
    assert trained["stopped_when_solved"] and len(steps) == 3 and steps[0] == 0
    assert 2_000 <= model.num_timesteps < 3_000  # the second point past 0 is at 2000 steps
    with pytest.raises(ValueError, match="stop_when_solved must be a success rate"):
        RunSpec(**{**SPEC, "stop_when_solved": 1.5})
    with pytest.raises(ValueError, match="curve_every > 0"):
        RunSpec(**{**SPEC, "stop_when_solved": 0.9, "curve_every": 0})
    # a spec without the option keeps the dict of the runs made before it
    assert "stop_when_solved" not in RunSpec(**SPEC).to_dict()


def test_max_train_s_caps_the_policys_training_and_a_resumed_run_keeps_the_cap(tmp_path):
    """A wall-clock cap ends the training early; time spent before a resume counts against it."""
    import sb3_mattar.benchmark.runs as runs
    from sb3_mattar.benchmark.throughput import TrainingClock

    spec = RunSpec(**{**SPEC, "method": "no_task_rep", "unseen": [], "timesteps": 500_000, "max_train_s": 2.0})
    model, trained = runs.train_on_sources(spec, runs.get_method("no_task_rep"), str(tmp_path))
    assert trained["stopped_by_time_cap"] and not trained["stopped_when_solved"]
    assert 0 < model.num_timesteps < spec.timesteps
    timing = trained["timing_s"]
    # the cap is checked every env step, so it ends within one step (+ one rollout's updates) of the limit
    assert 2.0 <= timing["policy_train"] < 30.0 and timing["policy_train"] <= timing["train"]
    # the curve still ends at the final policy
    assert trained["curve"]["steps"][-1] == model.num_timesteps
    # a clock resumed with the time of earlier sessions
    assert TrainingClock(limit_s=10.0, spent_s=10.0).reached()
    assert not TrainingClock(limit_s=10.0, spent_s=9.0).reached() and not TrainingClock(spent_s=1e9).reached()
    with pytest.raises(ValueError, match="max_train_s must be a number of seconds > 0"):
        RunSpec(**{**SPEC, "max_train_s": 0})
    assert "max_train_s" not in RunSpec(**SPEC).to_dict()


_FINETUNE_CHILD = """
import json, sys
from sb3_mattar.benchmark.finetune_runs import finetune_run
from sb3_mattar.benchmark.spec import RunSpec
finetune_run(RunSpec(**json.loads(sys.argv[1])), sys.argv[2])
"""


def test_killed_finetune_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch):
    """Fine-tuning (the paper's 2M steps per curve) survives a kill as the source training does."""
    spec = RunSpec(**{**SPEC, "kind": "finetune", "method": "finetune", "timesteps": 400, "finetune_steps": 3_000})
    spec = RunSpec(**{**spec.to_dict(), "unseen": ["mattar/Spread-4-v0"], "finetune_eps": 0.3})
    killed, reference = str(tmp_path / "killed"), str(tmp_path / "reference")
    checkpoint = _killed_mid_run(_FINETUNE_CHILD, spec, killed)
    assert 1_000 <= MATTAR.load_checkpoint(checkpoint).num_timesteps < spec.finetune_steps

    monkeypatch.setenv(CHECKPOINT_ENV, "0.001")
    expected = finetune_run(spec, reference)  # the uninterrupted run
    resumed = finetune_run(spec, killed)
    assert resumed["resumes"] == 1 and expected["resumes"] == 0
    # the same curve, the same z and zero-shot figures (kept from before the kill), the same final policy
    for key in ("curve", "task_rep", "zero_shot", "final"):
        assert resumed[key] == expected[key], key
    assert resumed["throughput"]["collect"]["env_steps"] == expected["throughput"]["collect"]["env_steps"]
    assert not os.path.exists(checkpoint), "the checkpoint (buffers) is removed once the run's figures are computed"
