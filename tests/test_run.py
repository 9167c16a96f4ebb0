"""MATTAR runs on every shipped family, with SB3's callbacks, logger and evaluation; bad input is refused clearly."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import MockTeamEnv, make_mock_vec_env
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_mattar import MATTAR, LayoutError
from sb3_mattar.common.vec_env import get_layout, make_team_vec_env
from tests._settings import FAST


class RecordingWriter(KVWriter):
    """Keeps every key the logger dumps."""

    def __init__(self) -> None:
        self.keys: set[str] = set()
        self.values: list[dict] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.keys.update(key_values)
        self.values.append(dict(key_values))


def recording_logger() -> tuple[Logger, RecordingWriter]:
    writer = RecordingWriter()
    return Logger(folder=None, output_formats=[writer]), writer


@pytest.mark.parametrize(
    "env_id",
    ["mattar/Spread-2-v0", "mattar/Gather-3-v0", "mattar/Navigation-0-v0", "mattar/MPESpread-3-v0"],
)
def test_runs_on_every_family(env_id):
    model = MATTAR("PINPolicy", env_id, **FAST)
    logger, writer = recording_logger()
    model.set_logger(logger)
    model.learn(300, log_interval=1)
    assert model.num_timesteps >= 300
    assert model._n_updates > 0
    for key in ("rollout/ep_rew_mean", "train/loss", "train/q_taken_mean", "train/epsilon", "time/fps"):
        assert key in writer.keys, key
    assert np.isfinite([v["train/loss"] for v in writer.values if "train/loss" in v]).all()


def test_runs_on_smax():
    # the SMAC-like family needs JAX (the `smax` extra); it has target actions ("attack enemy j")
    pytest.importorskip("jaxmarl")
    model = MATTAR("PINPolicy", "mattar/SMAX-3m-v0", **FAST)
    model.learn(300)
    assert model._n_updates > 0


def test_runs_with_target_actions():
    model = MATTAR("PINPolicy", make_mock_vec_env(2, n_agents=3, n_enemies=2), **FAST)
    model.learn(200)
    assert model._n_updates > 0
    obs = model.get_task_env(model.task_ids[0]).reset()
    actions, _ = model.predict(obs, deterministic=False)
    assert obs["action_mask"][np.arange(2)[:, None], np.arange(3)[None], actions].all()


def test_multi_task_round_robin_and_per_task_logs():
    model = MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Spread-3-v0"], **FAST)
    logger, writer = recording_logger()
    model.set_logger(logger)
    model.learn(600, log_interval=2)
    buffers = [model.get_task_buffer(t) for t in model.training_task_ids]
    assert all(len(b) > 0 for b in buffers)
    assert "rollout/success_rate" in writer.keys
    assert {"rollout/success_rate_Spread-2-v0", "rollout/success_rate_Spread-3-v0"} <= writer.keys
    z2, z3 = (model.get_task(t).z for t in model.training_task_ids)
    assert abs(float(z2 @ z3)) < 1e-5 and abs(float(z2 @ z2) - 1) < 1e-5


@pytest.mark.parametrize("schedule", ["per_task", "summed"])
def test_update_schedules_sample_the_right_buffers(schedule, monkeypatch):
    """per_task: every update reads only the buffer of the task just collected; summed: every source's."""
    model = MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Spread-3-v0"], update_schedule=schedule, **FAST)
    calls: list[tuple[str, ...]] = []
    original = model.train

    def recording_train(gradient_steps, batch_size=None, task_ids=None):
        chosen = tuple(task_ids) if task_ids is not None else tuple(model.training_task_ids)
        calls.append(chosen)
        return original(gradient_steps, batch_size, task_ids)

    monkeypatch.setattr(model, "train", recording_train)
    model.learn(800)
    assert model._n_updates > 0 and calls
    if schedule == "per_task":
        assert all(len(c) == 1 for c in calls) and {c[0] for c in calls} == set(model.training_task_ids)
    else:
        assert all(set(c) == set(model.training_task_ids) for c in calls)


@pytest.mark.parametrize("schedule", ["per_task", "summed"])
def test_a_budget_per_task_stops_each_task_at_its_own_steps(schedule):
    """Spread-2's episodes are short, Spread-3's long: with a budget per task each stops at its own count,
    the other goes on, and a finished task's buffer feeds no more updates (also under the summed schedule)."""
    tasks = ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]
    model = MATTAR("PINPolicy", tasks, update_schedule=schedule, use_task_rep=False, **FAST)
    budget = 300
    model.learn(10_000, timesteps_per_task=budget)
    steps, updates = model.task_timesteps, model.task_updates
    assert set(steps) == set(updates) == set(tasks)
    # a rollout finishes its n_envs episodes, so a task ends within one rollout past its budget
    limits = {task: model.get_task(task).episode_limit for task in tasks}
    for task in tasks:
        assert budget <= steps[task] < budget + FAST["n_envs"] * limits[task]
    assert model.num_timesteps == sum(steps.values()) < 10_000
    assert all(n > 0 for n in updates.values()) and model._n_updates >= max(updates.values())
    if schedule == "summed":  # Spread-3's long episodes use up its budget first; then Spread-2 learns alone
        assert updates["mattar/Spread-2-v0"] > updates["mattar/Spread-3-v0"]
    # learning again with the same budget: every task has it, nothing is collected or updated
    before = (dict(model.task_timesteps), dict(model.task_updates), model._n_updates)
    model.learn(10_000, timesteps_per_task=budget, reset_num_timesteps=False)
    assert (model.task_timesteps, model.task_updates, model._n_updates) == before
    # the budget counts across calls: a larger one goes on from where the tasks are
    model.learn(10_000, timesteps_per_task=budget + 200, reset_num_timesteps=False)
    assert all(model.task_timesteps[task] >= budget + 200 for task in tasks)
    with pytest.raises(ValueError, match="timesteps_per_task"):
        model.learn(100, timesteps_per_task=0)


def test_updates_follow_episodes_or_env_steps():
    """update_unit="episode": a task's updates follow its episode count; "step": its env steps, so a task
    of short episodes (Spread-2) no longer buys more updates per env step than one of longer ones (Spread-3)."""
    tasks = ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]
    per = {}
    for unit, gradient_steps in (("episode", 1.0), ("step", 0.1)):
        model = MATTAR("PINPolicy", tasks, update_unit=unit, gradient_steps=gradient_steps, use_task_rep=False, **FAST)
        model.learn(10_000, timesteps_per_task=400)
        episodes = {t: model._runners[t].n_episodes for t in tasks}
        per[unit] = {t: (model.task_updates[t], episodes[t], model.task_timesteps[t]) for t in tasks}
    for t in tasks:  # updates start once a buffer holds a batch: up to batch_size episodes owe none
        updates, episodes, steps = per["episode"][t]
        assert episodes - FAST["batch_size"] - FAST["n_envs"] <= updates <= episodes
        updates, episodes, steps = per["step"][t]
        assert updates <= 0.1 * steps and updates >= 0.1 * steps - 60  # 60: the steps of the first batch's episodes
    ratio = {unit: per[unit]["mattar/Spread-2-v0"][0] / per[unit]["mattar/Spread-3-v0"][0] for unit in per}
    assert ratio["episode"] > ratio["step"]
    with pytest.raises(ValueError, match="update_unit"):
        MATTAR("PINPolicy", tasks, update_unit="rollout", **FAST)


def test_a_shuffled_task_order_visits_every_task_once_per_round():
    tasks = ["mattar/Spread-2-v0", "mattar/Spread-3-v0", "mattar/Spread-4-v0"]
    model = MATTAR("PINPolicy", tasks, task_order="shuffled", use_task_rep=False, **FAST)
    visits: list[str] = []
    original = model.collect_rollout

    def recording(runner, callback):
        visits.append(runner.info.task_id)
        return original(runner, callback)

    model.collect_rollout = recording
    model.learn(1500)
    rounds = [visits[k : k + 3] for k in range(0, len(visits) - len(visits) % 3, 3)]
    assert len(rounds) >= 4 and all(sorted(r) == sorted(tasks) for r in rounds)
    assert len({tuple(r) for r in rounds}) > 1  # the order changes between rounds
    # the order is the seed's and the round's: another model of the same seed visits the tasks alike
    assert [model._task_position(i, 3) for i in range(12)] == [
        MATTAR("PINPolicy", tasks, task_order="shuffled", use_task_rep=False, **FAST)._task_position(i, 3) for i in range(12)
    ]
    with pytest.raises(ValueError, match="task_order"):
        MATTAR("PINPolicy", tasks, task_order="random", **FAST)


@pytest.mark.parametrize("timeout_as_terminal", [False, True])
def test_the_time_limit_step_is_a_truncation_or_terminal(timeout_as_terminal):
    """Random play on Spread-4 mostly runs into the limit: a truncation bootstraps (not terminal), unless
    ``timeout_as_terminal`` stores the limit step as terminal, as the authors' runner does."""
    model = MATTAR("PINPolicy", ["mattar/Spread-4-v0"], timeout_as_terminal=timeout_as_terminal, use_task_rep=False, **FAST)
    model.learn(600)
    buffer = model.get_task_buffer("mattar/Spread-4-v0")
    n, limit = len(buffer), model.get_task("mattar/Spread-4-v0").episode_limit
    lengths = buffer.data["filled"][:n].sum(axis=1)
    terminated = buffer.data["terminated"][:n].any(axis=1)
    successes = buffer.data["reward"][:n].sum(axis=1) > 0
    timed_out = (lengths == limit) & ~successes
    assert timed_out.sum() >= 3
    assert terminated[timed_out].all() == timeout_as_terminal and terminated[timed_out].any() == timeout_as_terminal
    assert terminated[successes].all()


@pytest.mark.parametrize("schedule", ["per_task", "global"])
def test_exploration_anneals_per_task_or_over_all_steps(schedule):
    model = MATTAR(
        "PINPolicy",
        ["mattar/Spread-2-v0", "mattar/Spread-3-v0"],
        exploration_schedule=schedule,
        exploration_steps=1000,
        **FAST,
    )
    model.learn(1000)
    runners = list(model._runners.values())
    steps = [r.n_steps for r in runners]
    assert sum(steps) == model.num_timesteps
    eps = [model._epsilon(r) for r in runners]
    if schedule == "per_task":
        # each task is halfway through its own decay
        assert eps == pytest.approx([1.0 - 0.95 * min(1.0, n / 1000) for n in steps])
        assert min(eps) > 0.05
    else:
        assert eps == pytest.approx([model.exploration_final_eps] * 2)


@pytest.mark.parametrize("schedule", ["per_task", "global"])
def test_target_syncs_count_each_tasks_episodes_or_all(schedule, monkeypatch):
    """Per task, a sync comes every ``target_update_interval`` episodes of each task (interval x n_tasks
    over all): each task's value fits as many of its own updates between syncs as it would alone."""
    tasks = ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]
    kwargs = {**FAST, "use_task_rep": False, "target_update_interval": 6}
    model = MATTAR("PINPolicy", tasks, target_update_schedule=schedule, **kwargs)
    syncs = []
    original = model.policy.update_target

    def episodes() -> int:
        return sum(runner.n_episodes for runner in model._runners.values())

    monkeypatch.setattr(model.policy, "update_target", lambda: (syncs.append(episodes()), original()))
    model.learn(2000)
    interval = 6 * (len(tasks) if schedule == "per_task" else 1)
    # a sync comes within one rollout (n_envs episodes) of every multiple of the interval
    marks = list(range(interval, episodes() + 1, interval))
    assert len(syncs) >= 3 and len(syncs) in (len(marks), len(marks) + 1), (syncs, marks)
    assert all(0 <= n - mark < FAST["n_envs"] for n, mark in zip(syncs, marks, strict=False)), (syncs, marks)
    with pytest.raises(ValueError, match="target_update_schedule must be one of"):
        MATTAR("PINPolicy", tasks, target_update_schedule="sometimes", **FAST)


def test_td_lambda_feeds_the_td_loss():
    kwargs = {**FAST, "use_task_rep": False}
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **kwargs)
    model.learn(400)
    buffer = model.get_task_buffer(model.training_task_ids[0])
    batch = buffer.sample(8, np.random.default_rng(0))
    layout = model.get_task(model.training_task_ids[0]).layout
    losses = {}
    for lam in (0.0, 0.6, 1.0):
        model.td_lambda = lam
        losses[lam] = model._td_loss(batch, layout, None)[0].item()
    assert len({round(v, 6) for v in losses.values()}) == 3, losses
    with pytest.raises(ValueError, match=r"td_lambda must be a number in \[0, 1\]"):
        MATTAR("PINPolicy", "mattar/Spread-2-v0", td_lambda=1.5, **kwargs)
    with pytest.raises(ValueError, match="update_schedule must be one of"):
        MATTAR("PINPolicy", "mattar/Spread-2-v0", update_schedule="round_robin", **kwargs)


def test_two_navigation_sources_and_evaluate():
    model = MATTAR("PINPolicy", ["mattar/Navigation-0-v0", "mattar/Navigation-4-v0"], **FAST)
    model.learn(200)
    result = model.evaluate(["mattar/Navigation-0-v0", "mattar/Navigation-4-v0"], n_episodes=4, seed=5)
    assert set(result["per_task"]) == {"mattar/Navigation-0-v0", "mattar/Navigation-4-v0"}
    # a list is each task evaluated alone (task k with seed + k), and the means over the tasks
    for k, (task_id, r) in enumerate(result["per_task"].items()):
        alone = model.evaluate(task_id, n_episodes=4, seed=5 + k)
        assert {**r, "task_id": task_id} == alone
    assert result["success_rate"] == np.mean([r["success_rate"] for r in result["per_task"].values()])
    # the same observation shape fits both tasks: predict needs to be told which one
    obs = make_team_vec_env("mattar/Navigation-0-v0", n_envs=1).reset()
    model.current_task = None
    with pytest.raises(ValueError, match="fits several tasks"):
        model.predict(obs)
    actions_0, _ = model.predict(obs, task_id="mattar/Navigation-0-v0", deterministic=True)
    assert actions_0.shape == (1, 2)


def test_callbacks_checkpoint_eval_stop_and_progress_bar(tmp_path):
    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 120

    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    eval_env = make_team_vec_env("mattar/Spread-2-v0", n_envs=1, seed=1)
    eval_cb = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=40, log_path=str(tmp_path / "eval"), warn=False)
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), name_prefix="mattar")
    model.learn(1000, callback=[checkpoint, eval_cb, StopAt()], progress_bar=True)
    assert 120 <= model.num_timesteps < 200
    assert len(os.listdir(tmp_path / "ckpt")) >= 1
    assert eval_cb.evaluations_results, "EvalCallback did not evaluate"
    assert MATTAR.load(str(tmp_path / "ckpt" / sorted(os.listdir(tmp_path / "ckpt"))[0])).task_ids == model.task_ids


def test_tensorboard_log(tmp_path):
    pytest.importorskip("tensorboard")
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", tensorboard_log=str(tmp_path), **FAST)
    model.learn(150, tb_log_name="run", log_interval=1)
    run_dirs = os.listdir(tmp_path)
    assert run_dirs and any(f.startswith("events.out") for f in os.listdir(tmp_path / run_dirs[0]))


def test_evaluate_policy_and_predict_single_observation():
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    eval_env = make_team_vec_env("mattar/Spread-2-v0", n_envs=2, seed=3)
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=4)
    # SB3's evaluation loop and ours play the same greedy episodes on the same seeds
    ours = model.evaluate("mattar/Spread-2-v0", n_episodes=4, n_envs=2, seed=3)
    assert mean == pytest.approx(ours["mean_return"]) and std == pytest.approx(ours["std_return"])
    single = MockTeamEnv(n_agents=2)
    model2 = MATTAR("PINPolicy", make_mock_vec_env(1, n_agents=2), **FAST)
    obs, _ = single.reset(seed=0)
    action, state = model2.predict(obs, deterministic=True)
    # the GRU state (64) and the previous action
    assert action.shape == (2,) and state.shape == (1, 2, 65) == (1, 2, model2.policy.agent_net.state_dim)
    action2, state2 = model2.predict(obs, state=state, deterministic=True)
    assert not np.allclose(state, state2), "the GRU state must be carried through `state`"
    _, reset_state = model2.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_allclose(reset_state, state)


def test_keyboard_interrupt_leaves_a_usable_model(tmp_path):
    class Interrupt(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 100:
                raise KeyboardInterrupt
            return True

    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    with pytest.raises(KeyboardInterrupt):
        model.learn(1000, callback=Interrupt())
    assert model.num_timesteps == 100
    model.save(tmp_path / "interrupted.zip")
    model.learn(100, reset_num_timesteps=False)
    assert model.num_timesteps >= 200
    assert MATTAR.load(tmp_path / "interrupted.zip").num_timesteps == 100


def test_task_rep_options():
    with pytest.raises(ValueError, match="task_rep must be one of"):
        MATTAR("PINPolicy", "mattar/Spread-2-v0", task_rep="mean")
    zero = MATTAR("PINPolicy", "mattar/Spread-2-v0", task_rep="zero", **FAST)
    zero.register_task("mattar/Spread-3-v0", np.ones(32), layout=zero.get_task("mattar/Spread-2-v0").layout)
    assert not zero.task_z("mattar/Spread-3-v0").any()
    assert zero.task_z("mattar/Spread-2-v0").any(), "sources keep their z"
    ablation = MATTAR("PINPolicy", "mattar/Spread-2-v0", use_task_rep=False, **FAST)
    assert ablation.policy.z_dim == 0
    ablation.learn(100)
    assert ablation.explainer is None


def test_setup_representation_hook_runs_once(monkeypatch):
    calls = []
    monkeypatch.setattr(MATTAR, "train_explainer", lambda self, **kwargs: calls.append(1))
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    model.learn(50)
    model.learn(50)
    assert calls == [1]
    MATTAR("PINPolicy", "mattar/Spread-2-v0", use_task_rep=False, **FAST).learn(50)
    assert calls == [1]


def test_evaluate_with_a_given_z_on_an_unregistered_env():
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    with pytest.raises(KeyError, match="unknown task 'mattar/Spread-5-v0'"):
        model.evaluate("mattar/Spread-5-v0", n_episodes=2)
    result = model.evaluate("mattar/Spread-5-v0", n_episodes=2, z=np.zeros(32, dtype=np.float32))
    assert result["n_episodes"] == 2
    # a VecEnv of a registered task: its task id comes from the env
    result = model.evaluate(make_team_vec_env("mattar/Spread-2-v0", n_envs=2, seed=0), n_episodes=3)
    assert result["task_id"] == "mattar/Spread-2-v0" and result["n_episodes"] == 3


# -- bad input -------------------------------------------------------------------------------------
def test_layouts_of_different_width_are_refused():
    with pytest.raises(LayoutError, match="token width"):
        MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/MPESpread-3-v0"], **FAST)
    with pytest.raises(LayoutError, match="entity types differ"):
        MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Navigation-0-v0"], **FAST)


def test_not_a_task_is_refused():
    with pytest.raises(TypeError, match="TeamEnv"):
        MATTAR("PINPolicy", gym.make("CartPole-v1"))
    with pytest.raises(TypeError, match="TeamEnv"):
        MATTAR("PINPolicy", 42)


def test_more_sources_than_dimensions_is_refused():
    with pytest.raises(ValueError, match="task_rep_dim >= number of sources"):
        MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Spread-3-v0", "mattar/Spread-4-v0"], task_rep_dim=2, **FAST)


def test_predict_with_a_wrong_observation_shape():
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    obs = make_team_vec_env("mattar/Spread-2-v0", n_envs=1).reset()
    with pytest.raises(ValueError, match="shape"):
        model.predict({**obs, "obs": obs["obs"][..., :-1]})
    with pytest.raises(ValueError, match="expects"):
        model.predict({**obs, "obs": obs["obs"][..., :-1]}, task_id="mattar/Spread-2-v0")
    with pytest.raises(ValueError, match="observation dict"):
        model.predict(obs["obs"])


def test_fine_tune_an_adapted_task_keeps_its_z():
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", **FAST)
    layout = get_layout(make_team_vec_env("mattar/Spread-3-v0"))
    z = np.linspace(-1, 1, 32).astype(np.float32)
    model.register_task("mattar/Spread-3-v0", z, layout=layout)
    model.learn(300, env="mattar/Spread-3-v0")
    assert model.training_task_ids == ["mattar/Spread-3-v0"]
    info = model.get_task("mattar/Spread-3-v0")
    assert not info.is_source
    np.testing.assert_array_equal(info.z, z)
    assert len(model.get_task_buffer("mattar/Spread-3-v0")) > 0


def test_sources_added_later_stay_orthonormal_without_a_seed():
    model = MATTAR("PINPolicy", ["mattar/Spread-2-v0", "mattar/Spread-3-v0"], **{**FAST, "seed": None})
    model.set_env(["mattar/Spread-4-v0"])
    zs = np.stack([model.get_task(t).z for t in model.source_task_ids])
    assert zs.shape == (3, 32)
    np.testing.assert_allclose(zs @ zs.T, np.eye(3), atol=1e-5)


def test_a_learning_rate_schedule_advances_with_training():
    """SB3's schedules read the remaining progress; learn() must update it, or a schedule stays at its start."""
    model = MATTAR("PINPolicy", "mattar/Spread-2-v0", learning_rate=lambda progress: 1e-3 * progress, **FAST)
    model.learn(600)
    lr = model.policy.optimizer.param_groups[0]["lr"]
    # the last rollout ends past total_timesteps: the remaining progress stops at 0, never below
    assert 0.0 <= model._current_progress_remaining < 0.5
    assert 0.0 <= lr < 0.5e-3
