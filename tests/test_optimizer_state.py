"""``optimizer_state="per_task"``: each task's updates step its own optimizer; the states are saved and resumed."""

from __future__ import annotations

import pytest
import torch as th

from sb3_mattar import MATTAR
from tests._settings import FAST

TASKS = ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]


def adam_steps(optimizer: th.optim.Optimizer) -> int:
    """Adam's step count (the same for every parameter that had a gradient)."""
    return max(int(s["step"]) for s in optimizer.state_dict()["state"].values())


def test_each_task_steps_its_own_optimizer(monkeypatch):
    model = MATTAR("PINPolicy", TASKS, optimizer_state="per_task", **FAST)
    stepped: list[str] = []
    original = model.train

    def train(gradient_steps, batch_size=None, task_ids=None):
        stepped.extend(task_ids * gradient_steps)
        original(gradient_steps, batch_size, task_ids)

    monkeypatch.setattr(model, "train", train)
    model.learn(600)
    task_opts = model.task_optimizers
    assert sorted(task_opts) == sorted(TASKS)
    # every update went to its own task's optimizer, none to the shared one
    for task_id in TASKS:
        assert adam_steps(task_opts.get(task_id)) == stepped.count(task_id) > 0
    assert model.policy.optimizer.state_dict()["state"] == {}
    # the moments differ: each holds its own task's gradients
    first, second = (task_opts.get(t).state_dict()["state"][0]["exp_avg"] for t in TASKS)
    assert not th.equal(first, second)


def test_shared_is_the_default_and_steps_the_policy_optimizer():
    model = MATTAR("PINPolicy", TASKS, **FAST)
    model.learn(300)
    assert model.optimizer_state == "shared" and model.task_optimizers is None
    assert adam_steps(model.policy.optimizer) == model._n_updates > 0


def test_task_states_survive_save_load_and_checkpoints(tmp_path):
    model = MATTAR("PINPolicy", TASKS, optimizer_state="per_task", **FAST)
    model.learn(400)
    model.save(tmp_path / "model.zip")
    model.save_checkpoint(tmp_path / "checkpoint.zip")
    for loaded in (MATTAR.load(tmp_path / "model.zip"), MATTAR.load_checkpoint(tmp_path / "checkpoint.zip", env=TASKS)):
        assert sorted(loaded.task_optimizers) == sorted(TASKS)
        for task_id in TASKS:
            a, b = model.task_optimizers.get(task_id).state_dict(), loaded.task_optimizers.get(task_id).state_dict()
            assert a["state"].keys() == b["state"].keys()
            for k in a["state"]:
                assert all(th.equal(th.as_tensor(v), th.as_tensor(b["state"][k][n])) for n, v in a["state"][k].items())
    # the resumed optimizers step the loaded policy's own parameters
    loaded.learn(200, reset_num_timesteps=False)
    params = {id(p) for p in loaded.policy.online_parameters()}
    for task_id in TASKS:
        group = loaded.task_optimizers.get(task_id).param_groups[0]["params"]
        assert {id(p) for p in group} == params


def test_per_task_state_needs_per_task_updates():
    with pytest.raises(ValueError, match="optimizer_state='per_task' needs update_schedule='per_task'"):
        MATTAR("PINPolicy", TASKS, optimizer_state="per_task", update_schedule="summed", **FAST)
    with pytest.raises(ValueError, match="optimizer_state must be one of"):
        MATTAR("PINPolicy", TASKS, optimizer_state="each", **FAST)
