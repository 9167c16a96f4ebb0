"""The same seed twice gives identical actions, losses and parameters (CPU)."""

from __future__ import annotations

import numpy as np
import torch as th
from conftest import make_mock_vec_env
from test_run import recording_logger

from sb3_mattar import MATTAR


def run(seed: int, env, task_id: str = "mattar/Spread-2-v0") -> tuple[MATTAR, list[float], np.ndarray]:
    model = MATTAR(
        "PINPolicy",
        env(),
        n_envs=2,
        batch_size=4,
        buffer_size=50,
        target_update_interval=10,
        seed=seed,
        phase1_kwargs={"steps": 200, "updates": 5},
    )
    logger, writer = recording_logger()
    model.set_logger(logger)
    model.learn(400, log_interval=1)
    losses = [v["train/loss"] for v in writer.values if "train/loss" in v]
    obs = model.get_task_env(task_id).reset()
    actions, _ = model.predict(obs, deterministic=False, task_id=task_id)
    return model, losses, actions


def test_same_seed_same_run():
    def envs():
        return ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]

    model_a, losses_a, actions_a = run(3, envs)
    model_b, losses_b, actions_b = run(3, envs)
    assert len(losses_a) > 3
    assert losses_a == losses_b
    np.testing.assert_array_equal(actions_a, actions_b)
    for (k, a), b in zip(model_a.policy.state_dict().items(), model_b.policy.state_dict().values(), strict=True):
        assert th.equal(a, b), k
    _, losses_c, _ = run(4, envs)
    assert losses_c != losses_a, "a different seed must give a different run"


def test_same_seed_same_run_with_targets():
    def envs():
        return make_mock_vec_env(2, n_agents=3, n_enemies=2, task_id="mock/targets")

    model_a, losses_a, actions_a = run(0, envs, "mock/targets")
    model_b, losses_b, actions_b = run(0, envs, "mock/targets")
    assert losses_a == losses_b and len(losses_a) > 0
    np.testing.assert_array_equal(actions_a, actions_b)
