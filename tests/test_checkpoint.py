"""Checkpoints: a run stopped and resumed from a checkpoint repeats the uninterrupted run exactly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_mattar import MATTAR, MATTARCheckpointCallback
from sb3_mattar.common.serialization import read_tree, write_tree
from sb3_mattar.mattar.checkpoint import CheckpointError, read_checkpoint
from tests._settings import FAST, set_at

TASKS = ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]
# phase 1 kept tiny; two tasks so that the paused task's envs sit mid-episode at a checkpoint
SETTINGS = {**FAST, "phase1_kwargs": {"steps": 100, "updates": 3}, "exploration_steps": 600}


def new_model(**kwargs) -> MATTAR:
    return MATTAR("PINPolicy", TASKS, **{**SETTINGS, **kwargs})


def assert_same_run(a: MATTAR, b: MATTAR) -> None:
    """Counters, epsilon, buffers, running episodes, parameters, optimizer and random state all equal."""
    for name in ("num_timesteps", "_n_updates", "_episode_num", "_episodes_since_target_update", "_rollout_index"):
        assert getattr(a, name) == getattr(b, name), name
    assert a._gradient_step_debt == b._gradient_step_debt
    assert a.exploration_rate == b.exploration_rate
    assert list(a._runners) == list(b._runners)
    for task_id, ra in a._runners.items():
        rb = b._runners[task_id]
        assert (ra.buffer.pos, ra.buffer.full, ra.n_episodes) == (rb.buffer.pos, rb.buffer.full, rb.n_episodes)
        for key in ra.buffer.data:
            np.testing.assert_array_equal(ra.buffer.data[key], rb.buffer.data[key], err_msg=key)
        np.testing.assert_array_equal(ra.buffer.step_in_episode, rb.buffer.step_in_episode)
        assert list(ra.ep_rewards) == list(rb.ep_rewards)
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert all(th.equal(sa[k], sb[k]) for k in sa)
    assert a._rng.bit_generator.state == b._rng.bit_generator.state
    assert [(e["r"], e["l"]) for e in a.ep_info_buffer] == [(e["r"], e["l"]) for e in b.ep_info_buffer]


def stochastic_actions(model: MATTAR, task_id: str, steps: int = 5) -> np.ndarray:
    env = model.get_task_env(task_id)
    obs, state, out = model._runners[task_id].last_obs, None, []
    for _ in range(steps):
        actions, state = model.predict(obs, state, deterministic=False, task_id=task_id)
        out.append(actions)
        obs, *_ = env.step(actions)
    return np.stack(out)


@pytest.fixture(scope="module")
def uninterrupted():
    model = new_model()
    model.learn(800)
    return model


def test_resumed_run_equals_uninterrupted(uninterrupted, tmp_path):
    path = tmp_path / "ckpt.zip"
    first = new_model()
    checkpoint = MATTARCheckpointCallback(path, save_freq=10**9)  # only the save at the end of learn()
    first.learn(400, callback=checkpoint)
    assert checkpoint.n_saves == 1 and path.exists()
    resumed = MATTAR.load_checkpoint(path)  # tasks rebuilt from their ids
    assert_same_run(first, resumed)
    # envs of the paused task are mid-episode: running episodes, GRU states and env states come back
    for task_id, runner in first._runners.items():
        for key, value in runner.last_obs.items():
            np.testing.assert_array_equal(value, resumed._runners[task_id].last_obs[key])
        assert th.equal(runner.hidden, resumed._runners[task_id].hidden)
    assert any(r.buffer.step_in_episode.any() for r in first._runners.values())
    resumed.learn(800 - resumed.num_timesteps, reset_num_timesteps=False)
    assert_same_run(uninterrupted, resumed)
    # the same stochastic actions from here on (model generator, envs and GRU states)
    a, b = stochastic_actions(uninterrupted, TASKS[1]), stochastic_actions(resumed, TASKS[1])
    np.testing.assert_array_equal(a, b)


def test_a_warm_start_checkpoint_without_buffers_resumes_the_counters(tmp_path):
    """The full checkpoint is gone (a new machine): the small one without buffers resumes the model, optimizer,
    targets, counters, epsilon and statistics; the buffers refill from new episodes, and the model says so."""
    model = new_model()
    model.learn(600)
    full, small = tmp_path / "full.zip", tmp_path / "small.zip"
    model.save_checkpoint(full)
    model.save_checkpoint(small, extra={"curve": [1, 2]}, buffers=False)
    assert os.path.getsize(small) < os.path.getsize(full)
    assert all(task["buffer"] is None and task["running"] is None for task in read_checkpoint(small)["tasks"])
    assert all(task["buffer"] is not None for task in read_checkpoint(full)["tasks"])
    os.remove(full)
    with pytest.warns(UserWarning, match="holds no episode buffers"):
        resumed = MATTAR.load_checkpoint(small)
    assert resumed.resumed_without_buffers and resumed.checkpoint_extra == {"curve": [1, 2]}
    for name in ("num_timesteps", "_n_updates", "_episode_num", "_episodes_since_target_update", "_rollout_index"):
        assert getattr(resumed, name) == getattr(model, name), name
    assert resumed.task_timesteps == model.task_timesteps and resumed.task_updates == model.task_updates
    assert resumed.exploration_rate == model.exploration_rate
    sa, sb = model.policy.state_dict(), resumed.policy.state_dict()
    assert all(th.equal(sa[k], sb[k]) for k in sa)  # online and target networks
    assert str(model.policy.optimizer.state_dict()) == str(resumed.policy.optimizer.state_dict())
    assert all(len(resumed.get_task_buffer(t)) == 0 for t in TASKS)
    updates = resumed._n_updates
    resumed.learn(600, reset_num_timesteps=False)
    assert all(len(resumed.get_task_buffer(t)) > 0 for t in TASKS) and resumed._n_updates > updates
    assert not MATTAR.load_checkpoint(_full_again(model, tmp_path)).resumed_without_buffers


def _full_again(model: MATTAR, tmp_path) -> str:
    return str(model.save_checkpoint(tmp_path / "again.zip"))


def test_callback_saves_on_schedule_at_rollout_starts(tmp_path):
    path = tmp_path / "run" / "ckpt"
    saved_at = []
    model = new_model(use_task_rep=False)

    class Spy(MATTARCheckpointCallback):
        def save(self):
            out = super().save()
            saved_at.append(self.model.num_timesteps)
            # a rollout start: the finished rollouts' updates are done, no rollout is half-counted
            return out

    model.learn(600, callback=Spy(path, save_freq=150, save_on_training_end=False, extra=lambda: {"n": len(saved_at)}))
    assert len(saved_at) >= 3
    assert all(later - earlier >= 150 for earlier, later in zip(saved_at, saved_at[1:], strict=False))
    assert (tmp_path / "run" / "ckpt.zip").exists()
    assert not [f for f in os.listdir(tmp_path / "run") if ".tmp-" in f]
    loaded = MATTAR.load_checkpoint(path)
    assert loaded.num_timesteps == saved_at[-1]
    assert loaded.checkpoint_extra == {"n": len(saved_at) - 1}


def test_time_schedule(tmp_path):
    model = new_model(use_task_rep=False)
    callback = MATTARCheckpointCallback(tmp_path / "c.zip", save_interval_s=1e-9, save_on_training_end=False)
    model.learn(200, callback=callback)
    assert callback.n_saves >= 2


def test_callback_rejects_bad_schedule(tmp_path):
    with pytest.raises(ValueError, match="save_freq must be an int >= 1"):
        MATTARCheckpointCallback(tmp_path / "c.zip", save_freq=0)
    with pytest.raises(ValueError, match="save_interval_s must be > 0"):
        MATTARCheckpointCallback(tmp_path / "c.zip", save_interval_s=-1.0)


def test_checkpoint_is_a_model_and_a_model_is_no_checkpoint(tmp_path):
    model = new_model(use_task_rep=False)
    model.learn(100)
    path = model.save_checkpoint(tmp_path / "c")
    assert path.name == "c.zip"
    assert MATTAR.load(path).num_timesteps == model.num_timesteps
    model.save(tmp_path / "model.zip")
    with pytest.raises(CheckpointError, match="saved model without run state"):
        MATTAR.load_checkpoint(tmp_path / "model.zip")
    # the run state holds no pickle: JSON and .npy members only
    with zipfile.ZipFile(path) as archive:
        members = [n for n in archive.namelist() if n.startswith("mattar/")]
    assert members and all(n.endswith((".json", ".npy")) for n in members)


def test_resume_needs_the_same_tasks(tmp_path):
    model = new_model(use_task_rep=False)
    model.learn(100)
    path = model.save_checkpoint(tmp_path / "c.zip")
    with pytest.raises(CheckpointError, match="trains on tasks"):
        MATTAR.load_checkpoint(path, env=["mattar/Spread-2-v0"])
    # the same tasks in another order: the checkpoint's round-robin order is kept
    resumed = MATTAR.load_checkpoint(path, env=list(reversed(TASKS)))
    assert resumed.training_task_ids == TASKS


def test_envs_without_state_restart_their_episodes(tmp_path):
    from tests.conftest import make_mock_vec_env

    model = MATTAR("PINPolicy", make_mock_vec_env(n_envs=2), **{**SETTINGS, "use_task_rep": False})
    model.learn(150)
    path = model.save_checkpoint(tmp_path / "c.zip")
    resumed = MATTAR.load_checkpoint(path, env=make_mock_vec_env(n_envs=2))
    runner = resumed._runners[model.training_task_ids[0]]
    assert runner.last_obs is None  # a DummyVecEnv cannot save its envs: new episodes start
    buffer = model.get_task_buffer(model.training_task_ids[0])
    np.testing.assert_array_equal(runner.buffer.data["obs"], buffer.data["obs"])
    assert (resumed.num_timesteps, resumed._n_updates) == (model.num_timesteps, model._n_updates)
    resumed.learn(100, reset_num_timesteps=False)
    assert resumed.num_timesteps >= model.num_timesteps + 100


def test_sb3_checkpoint_callback_saves_the_buffers(tmp_path):
    model = new_model(use_task_rep=False)
    callback = CheckpointCallback(save_freq=100, save_path=str(tmp_path), name_prefix="m", save_replay_buffer=True)
    model.learn(300, callback=callback)
    buffers = sorted(f for f in os.listdir(tmp_path) if f.startswith("m_replay_buffer_"))
    assert buffers, os.listdir(tmp_path)
    fresh = new_model(use_task_rep=False)
    fresh.load_replay_buffer(tmp_path / buffers[-1])
    assert all(len(fresh.get_task_buffer(t)) > 0 for t in TASKS)


_CHILD = textwrap.dedent(
    """
    import os, sys, time
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback
    from sb3_mattar import MATTAR, MATTARCheckpointCallback

    th.set_num_threads(1)
    ckpt, marker, settings = sys.argv[1], sys.argv[2], eval(sys.argv[3])

    class HangAfterCheckpoint(BaseCallback):
        # once a checkpoint exists and training went on past it, tell the parent and wait to be killed
        def _on_step(self):
            if os.path.exists(ckpt) and self.model.num_timesteps >= 250:
                open(marker, "w").close()
                time.sleep(60)
            return True

    model = MATTAR("PINPolicy", settings.pop("tasks"), **settings)
    model.learn(400, callback=[MATTARCheckpointCallback(ckpt, save_freq=100), HangAfterCheckpoint()])
    """
)


def test_resume_after_sigkill(tmp_path):
    ckpt, marker = tmp_path / "ckpt.zip", tmp_path / "killed-here"
    settings = {**SETTINGS, "use_task_rep": False}
    args = [sys.executable, "-c", _CHILD, str(ckpt), str(marker), repr({**settings, "tasks": TASKS})]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([os.getcwd(), *sys.path])}
    child = subprocess.Popen(args, env=env, stderr=subprocess.PIPE)
    try:
        # the uninterrupted run, while the child starts
        reference = MATTAR("PINPolicy", TASKS, **settings)
        reference.learn(400)
        deadline = time.monotonic() + 120
        while not marker.exists():
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, "the child never reached its checkpoint"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait()
    assert child.returncode == -signal.SIGKILL
    resumed = MATTAR.load_checkpoint(ckpt)
    assert 100 <= resumed.num_timesteps < 400
    resumed.learn(400 - resumed.num_timesteps, reset_num_timesteps=False)
    assert reference._n_updates > 0
    assert_same_run(reference, resumed)
    assert [len(resumed.get_task_buffer(t)) for t in TASKS] == [len(reference.get_task_buffer(t)) for t in TASKS]


def test_previous_actions_survive_a_checkpoint(tmp_path):
    """With ``last_action`` the running episodes' recurrent states hold the previous actions: a resumed
    run still repeats the uninterrupted one."""
    kwargs = {"policy_kwargs": {"last_action": True}, "use_task_rep": False}
    reference = new_model(**kwargs)
    reference.learn(600)
    path = tmp_path / "ckpt.zip"
    first = new_model(**kwargs)
    first.learn(300, callback=MATTARCheckpointCallback(path, save_freq=10**9))
    states = [runner.hidden for runner in first._runners.values()]
    assert all(h.shape[-1] == first.policy.agent_net.hidden_dim + 1 for h in states)
    assert max(h[..., -1].max() for h in states) >= 1  # a running episode's previous action
    resumed = MATTAR.load_checkpoint(path)
    assert resumed.policy.agent_net.last_action
    resumed.learn(600 - resumed.num_timesteps, reset_num_timesteps=False)
    assert_same_run(reference, resumed)
    # predict() hands the same state back and forth
    obs = reference._runners[TASKS[0]].last_obs
    actions, state = reference.predict(obs, None, deterministic=True, task_id=TASKS[0])
    assert state.shape[-1] == reference.policy.agent_net.state_dim
    np.testing.assert_array_equal(state[..., -1], actions + 1)


# -- a checkpoint's running state is checked field by field ----------------------------------------
def rewrite_run_state(src, dst, change) -> None:
    """Copy checkpoint ``src`` to ``dst`` with ``change(running)`` applied to the first task's running state."""
    prefix = "mattar/checkpoint"
    with zipfile.ZipFile(src) as archive, zipfile.ZipFile(dst, "w") as out:
        tree = read_tree(archive, prefix)
        change(tree["tasks"][0]["running"])
        for name in archive.namelist():
            if name != f"{prefix}.json" and not name.startswith(f"{prefix}/"):
                out.writestr(name, archive.read(name))
        write_tree(out, prefix, tree)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A checkpoint with running episodes and the previous-action input (the GRU state's last column)."""
    model = new_model(use_task_rep=False)
    assert model.policy.agent_net.last_action
    path = tmp_path_factory.mktemp("ckpt") / "ckpt.zip"
    model.learn(300, callback=MATTARCheckpointCallback(path, save_freq=10**9))
    return model, path


def _set(running, keys, change) -> None:
    *parents, last = keys
    for key in parents:
        running = running[key]
    running[last] = change(running[last])


@pytest.mark.parametrize(
    ("keys", "change", "message"),
    [
        (("hidden",), set_at((0, 1, 3), np.nan), r"saved GRU state is nan at index \(0, 1, 3\)"),
        (("hidden",), set_at((0, 1, 3), 1e30), r"GRU state holds 1e\+30 at index \(0, 1, 3\): GRU state values lie in"),
        (("hidden",), set_at((0, 2, -1), 1e30), r"saved GRU state holds previous action code 1e\+30 at index \(0, 2, 64\)"),
        (("hidden",), set_at((0, 0, -1), -1.0), r"GRU state holds previous action code -1 .*codes are whole numbers in"),
        (("hidden",), lambda a: a[..., :-1], r"saved GRU state has shape \(1, 4, 64\), expected shape \(1, 4, 65\)"),
        (("last_obs", "obs"), set_at((1, 0, 2), np.nan), r"saved observation 'obs' is nan at index \(1, 0, 2\)"),
        (("last_obs", "state"), lambda a: a.astype(np.int64), r"saved observation 'state' has dtype int64, expected float"),
        (("last_obs", "action_mask"), set_at((0, 1, 2), 2), r"saved observation 'action_mask' of agent 1 .*holds 2"),
        (("last_obs", "action_mask"), set_at((0, 1), 0), r"saved observation 'action_mask' of agent 1 .*no available action"),
        (("env", "core", "t"), lambda a: a[1:], r"saved env state 't' has shape \(1,\), expected \(2,\)"),
        (("env", "core", "t"), set_at(0, -3), r"saved env state 't' \[-3, \d+\] is outside \[0, \d+\]"),
        (("env", "core", "t"), lambda a: a.astype(np.float64), r"saved env state 't' has dtype float64, expected integer"),
        (("env", "core", "arrays", "cells"), lambda a: a[:1], r"env state 'cells' has shape \(1, 4\), expected \(2, 4\)"),
        (("env", "core", "rngs"), lambda r: [{"bit_generator": "PCG64"}, r[1]], r"env state .rngs.\[0\] is not a numpy"),
        (("env", "returns"), lambda a: a[:1], r"saved env state 'returns' has shape \(1,\), expected \(2,\)"),
        (("env", "returns"), set_at(1, np.inf), r"saved env state 'returns' is inf at index \(1,\)"),
        (("env", "lengths"), set_at(0, -1), r"saved env state 'lengths' .*\[-1, \d+\] is outside"),
        (("env", "seeds"), lambda seeds: [1.5, None], r"saved env state 'seeds' must be a list of 2 ints or None"),
    ],
)
def test_running_state_is_checked_on_load(checkpoint, tmp_path, keys, change, message):
    model, path = checkpoint
    bad = tmp_path / "bad.zip"
    rewrite_run_state(path, bad, lambda running: _set(running, keys, change))
    with pytest.raises(CheckpointError, match=r"task 'mattar/Spread-2-v0': (saved )?" + message):
        MATTAR.load_checkpoint(bad)
    # the same rewrite without the change loads and continues the run
    same = tmp_path / "same.zip"
    rewrite_run_state(path, same, lambda running: None)
    resumed = MATTAR.load_checkpoint(same)
    assert resumed.num_timesteps == model.num_timesteps and resumed._n_updates == model._n_updates
    np.testing.assert_array_equal(resumed._runners[TASKS[0]].hidden.numpy(), model._runners[TASKS[0]].hidden.numpy())
