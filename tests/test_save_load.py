"""Save / load in SB3's zip format: parameters, target networks, optimizer, task registry, replay buffers."""

from __future__ import annotations

import io
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch as th

from sb3_mattar import MATTAR
from sb3_mattar.common.vec_env import get_layout, make_team_vec_env
from tests._settings import FAST


def state_dicts_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    model = MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Spread-3-v0"], **FAST)
    model.learn(400)
    # an adapted (non-source) task must survive saving too
    layout = get_layout(make_team_vec_env("mattar/Spread-5-v0"))
    model.register_task("mattar/Spread-5-v0", np.full(32, 0.1, dtype=np.float32), layout=layout)
    path = tmp_path_factory.mktemp("model") / "mattar.zip"
    model.save(path)
    return model, path


def test_parameters_and_registry_round_trip(trained):
    model, path = trained
    loaded = MATTAR.load(path)
    assert state_dicts_equal(model.policy.state_dict(), loaded.policy.state_dict())
    # the target networks are saved too, and differ from the online ones after training
    state = loaded.policy.state_dict()
    online = {k: v for k, v in state.items() if k.startswith("agent_net.")}
    target = {k.replace("agent_net.", "agent_net_target.", 1): v for k, v in online.items()}
    assert target.keys() <= state.keys()
    assert any(not th.equal(state[k], v) for k, v in target.items())
    assert state_dicts_equal(model.explainer.state_dict(), loaded.explainer.state_dict())
    opt_a, opt_b = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert len(opt_a["state"]) == len(opt_b["state"]) > 0
    for k in opt_a["state"]:
        for name, value in opt_a["state"][k].items():
            assert th.equal(th.as_tensor(value), th.as_tensor(opt_b["state"][k][name]))
    assert loaded.task_ids == model.task_ids
    for task_id in model.task_ids:
        a, b = model.get_task(task_id), loaded.get_task(task_id)
        np.testing.assert_array_equal(a.z, b.z)
        assert a.layout == b.layout and a.is_source == b.is_source
    assert loaded.num_timesteps == model.num_timesteps


def test_same_deterministic_actions_after_load(trained):
    model, path = trained
    loaded = MATTAR.load(path)
    for task_id in ("mattar/Spread-2-v0", "mattar/Spread-3-v0", "mattar/Spread-5-v0"):
        env = make_team_vec_env(task_id, n_envs=4, seed=11)
        obs, state_a, state_b = env.reset(), None, None
        for _ in range(10):
            act_a, state_a = model.predict(obs, state_a, deterministic=True, task_id=task_id)
            act_b, state_b = loaded.predict(obs, state_b, deterministic=True, task_id=task_id)
            np.testing.assert_array_equal(act_a, act_b)
            obs, *_ = env.step(act_a)
    kwargs = {"n_episodes": 4, "seed": 5}
    assert model.evaluate("mattar/Spread-2-v0", **kwargs) == loaded.evaluate("mattar/Spread-2-v0", **kwargs)


def test_load_without_env_cannot_learn_but_with_env_can(trained):
    _, path = trained
    loaded = MATTAR.load(path)
    with pytest.raises(ValueError, match="no training task"):
        loaded.learn(10)
    # continue on the same sources, and on a new team size of the family (a new source, z orthogonal)
    resumed = MATTAR.load(path, env=["mattar/Spread-2-v0", "mattar/Spread-4-v0"])
    before = {k: v.clone() for k, v in resumed.policy.state_dict().items()}
    resumed.learn(500, reset_num_timesteps=False)
    assert not state_dicts_equal(before, resumed.policy.state_dict())
    assert resumed.get_task("mattar/Spread-4-v0").is_source
    zs = np.stack([resumed.get_task(t).z for t in resumed.source_task_ids])
    np.testing.assert_allclose(zs @ zs.T, np.eye(len(zs)), atol=1e-5)


def test_replay_buffer_round_trip(trained, tmp_path):
    model, _ = trained
    model.save_replay_buffer(tmp_path / "buffers.pkl")
    fresh = MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Spread-3-v0"], **FAST)
    fresh.load_replay_buffer(tmp_path / "buffers.pkl")
    for task_id in model.training_task_ids:
        a, b = model.get_task_buffer(task_id), fresh.get_task_buffer(task_id)
        assert len(a) == len(b) > 0 and a.pos == b.pos
        for key in a.data:
            np.testing.assert_array_equal(a.data[key], b.data[key])
    fresh.learn(50)  # trains from the loaded episodes
    assert fresh._n_updates > 0


# -- crash-safe save -------------------------------------------------------------------------------
def _save_forever(model: MATTAR, path, started) -> None:
    started.set()
    while True:
        model.save(path)


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="forks the test process")
def test_save_killed_at_any_moment_leaves_the_previous_file(tmp_path):
    """A child saving to one path again and again is SIGKILLed at 8 delays: the file always loads
    (a save that is not atomic leaves a broken file). Loading removes the killed saves' temporary files."""
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **{**FAST, "use_task_rep": False})
    path = tmp_path / "model.zip"
    model.save(path)
    expected = model.policy.state_dict()
    context = multiprocessing.get_context("fork")  # a forked child saves at once, without importing torch again
    mid_write = 0
    for delay in np.linspace(0.0, 0.2, 8):
        started = context.Event()
        child = context.Process(target=_save_forever, args=(model, path, started), daemon=True)
        child.start()
        assert started.wait(30)
        time.sleep(delay)
        child.kill()
        child.join()
        assert child.exitcode == -signal.SIGKILL
        mid_write += (tmp_path / f".model.zip.tmp-{child.pid}").exists()
        loaded = MATTAR.load(path)
        assert state_dicts_equal(loaded.policy.state_dict(), expected), f"after a kill at {delay:.3f} s"
        assert not list(tmp_path.glob(".model.zip.tmp-*")), "the load left a dead process's temporary file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]
    # the kills hit saves in progress (a save takes ~20 ms, the gap between two saves far less)
    assert mid_write >= 3


def test_save_removes_temporary_files_of_dead_processes_only(tmp_path):
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **{**FAST, "use_task_rep": False})
    finished = subprocess.Popen([sys.executable, "-c", "pass"])
    finished.wait()
    dead, alive = tmp_path / f".m.zip.tmp-{finished.pid}", tmp_path / f".m.zip.tmp-{os.getppid()}"
    other = tmp_path / f".other.zip.tmp-{finished.pid}"
    for f in (dead, alive, other):
        f.write_bytes(b"partial")
    model.save(tmp_path / "m.zip")
    # a live process may still be writing its file; another target's files are not this save's business
    assert not dead.exists() and alive.exists() and other.exists()
    assert MATTAR.load(tmp_path / "m.zip").num_timesteps == model.num_timesteps


def test_save_paths_follow_sb3(tmp_path):
    """``.zip`` is appended to a path without suffix, a folder's name gets ``_2``, a file object is written directly."""
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **{**FAST, "use_task_rep": False})
    model.save(tmp_path / "plain")
    model.save(str(tmp_path / "named.model"))
    (tmp_path / "folder.zip").mkdir()
    with pytest.warns(UserWarning, match="is a folder"):
        model.save(tmp_path / "folder.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.zip", "folder.zip_2", "named.model", "plain.zip"]
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    assert state_dicts_equal(MATTAR.load(buffer).policy.state_dict(), model.policy.state_dict())
    assert state_dicts_equal(MATTAR.load(tmp_path / "plain").policy.state_dict(), model.policy.state_dict())
