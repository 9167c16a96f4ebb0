"""Bad input gives a clear error (naming what is wrong and what is allowed) and leaves the model as it was.

One test per case: non-finite data and losses, bad action masks, broken task contracts,
hyperparameters out of range, wrong arguments of ``adapt`` / ``predict`` / ``register_task``.
"""

from __future__ import annotations

import json
import zipfile
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env import VecEnvWrapper

from sb3_mattar import MATTAR
from sb3_mattar.common.layout import EntityGroup, EntityLayout
from sb3_mattar.common.team_env import TaskContractError, TeamEnv
from sb3_mattar.common.validation import NonFiniteError
from sb3_mattar.common.vec_env import make_team_vec_env
from sb3_mattar.mattar.phase1 import train_explainer
from sb3_mattar.mattar.transfer import fit_task_weights
from sb3_mattar.mattar.transitions import collect_random_transitions
from tests._settings import FAST, set_at

TASK = "mattar/Spread-2-v0"
NO_REP = {**{k: v for k, v in FAST.items() if not k.startswith("repr")}, "use_task_rep": False}


def snapshot(model: MATTAR) -> dict[str, th.Tensor]:
    state = {f"policy.{k}": v.clone() for k, v in model.policy.state_dict().items()}
    if model.explainer is not None:
        state.update({f"explainer.{k}": v.clone() for k, v in model.explainer.state_dict().items()})
    return state


def assert_unchanged(model: MATTAR, before: dict[str, th.Tensor]) -> None:
    after = snapshot(model)
    assert after.keys() == before.keys()
    changed = [k for k in before if not th.equal(before[k], after[k])]
    assert not changed, f"parameters changed: {changed[:5]}"


def assert_buffer_clean(buffer) -> None:
    """The stored episodes hold no bad value: the episode that had one was not stored."""
    n = len(buffer)
    assert n < 2  # the other env copy may have finished a clean episode first
    for key in ("obs", "state", "reward"):
        assert np.isfinite(buffer.data[key][:n]).all(), key
    assert all(buffer.data["avail"][i, : buffer.data["filled"][i].sum() + 1].any(-1).all() for i in range(n))


# -- envs with faults ------------------------------------------------------------------------------
class Poison(VecEnvWrapper):
    """Puts ``value`` into one field of what the wrapped VecEnv returns at vectorised step ``at``.

    :param field: ``"obs"``, ``"state"``, ``"reward"``, ``"action_mask"`` or ``"terminal"`` (the
        terminal observation of the first episode that ends at or after step ``at``).
    """

    def __init__(self, venv, field: str, at: int, value: Any = np.nan, env: int = 0, agent: int = 1) -> None:
        super().__init__(venv)
        self.field, self.at, self.value, self.env_i, self.agent = field, at, value, env, agent
        self.t = 0

    def reset(self):
        self.t = 0
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.t += 1
        i, j = self.env_i, self.agent
        if self.field == "terminal":
            if self.t >= self.at and dones[i] and self.value is not None:
                infos[i]["terminal_observation"]["obs"][j, 0] = self.value
                self.value = None  # once
        elif self.t == self.at:
            if self.field == "reward":
                rewards = rewards.copy()
                rewards[i] = self.value
            elif self.field == "state":
                obs["state"][i, 2] = self.value
            elif self.field == "action_mask":
                obs["action_mask"] = obs["action_mask"].copy()  # the env keeps its own mask
                obs["action_mask"][i, j] = self.value
            else:
                obs["obs"][i, j, 1] = self.value
        return obs, rewards, dones, infos


class FaultyEnv(ParallelEnv):
    """A two-agent cooperative PettingZoo task with fault switches (each off by default).

    :param fault: ``"nan_obs"``, ``"inf_reward"``, ``"nan_state"``, ``"mask_minus_one"``, ``"mask_zero"``,
        ``"reward_missing"``, ``"state_none"``, ``"stranger"`` (an agent not in possible_agents) or None.
    :param at: the step (1-based) at which the fault happens.
    """

    metadata = {"name": "faulty", "render_modes": []}

    def __init__(self, fault: str | None = None, at: int = 3, limit: int = 6) -> None:
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents: list[str] = []
        self.fault, self.at, self.episode_limit, self.t = fault, at, limit, 0
        self.task_id = f"faulty/{fault}"
        self.layout = EntityLayout(
            n_agents=2,
            own_width=2,
            obs_groups=(EntityGroup("ally", 1, 2),),
            state_groups=(EntityGroup("agent", 2, 2),),
            n_basic_actions=3,
        )
        self._obs_space = spaces.Box(-10, 10, (4,), np.float32)
        self._act_space = spaces.Discrete(3)
        self.state_space = spaces.Box(-10, 10, (4,), np.float32)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def _now(self, fault: str) -> bool:
        return self.fault == fault and self.t == self.at

    def _observe(self) -> tuple[dict, dict]:
        obs = {a: np.full(4, 0.1 * (self.t + i), np.float32) for i, a in enumerate(self.agents)}
        if self._now("nan_obs"):
            obs["agent_1"][0] = np.nan
        mask = {a: np.array([1, 1, 1], dtype=np.int8) for a in self.agents}
        if self._now("mask_minus_one"):
            mask["agent_1"][1] = -1
        if self._now("mask_zero"):
            mask["agent_1"][:] = 0
        return obs, {a: {"action_mask": m} for a, m in mask.items()}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._observe()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        self.t += 1
        rewards = dict.fromkeys(self.agents, 0.5)
        if self._now("inf_reward"):
            rewards = dict.fromkeys(self.agents, np.inf)
        if self._now("reward_missing"):
            del rewards["agent_1"]
        if self._now("stranger"):
            self.agents = [*self.agents, "agent_9"]
        done = self.t >= self.episode_limit
        obs, infos = self._observe()
        terms, truncs = dict.fromkeys(self.agents, False), dict.fromkeys(self.agents, done)
        if done:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray | None:
        if self._now("state_none"):
            return None
        state = np.full(4, 0.1 * self.t, np.float32)
        if self._now("nan_state"):
            state[3] = np.nan
        return state


def run_faulty(fault: str, at: int = 3) -> None:
    env = TeamEnv(FaultyEnv(fault, at))
    env.reset(seed=0)
    for _ in range(at):
        env.step(np.zeros(2, dtype=np.int64))


# -- 1. non-finite data entering the learner -----------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "message"),
    [
        ("obs", r"task 'mattar/Spread-2-v0': obs of agent 1 returned by step 3 is nan \(episode of \d+ steps, env copy 0\)"),
        ("state", r"task 'mattar/Spread-2-v0': state returned by step 3 is inf"),
        ("reward", r"task 'mattar/Spread-2-v0': the reward of step 3 is nan"),
        ("terminal", r"obs of agent 1 returned by step \d+ \(the terminal observation\) is nan"),
    ],
)
def test_non_finite_env_data_stops_learn_before_anything_is_stored(field, message):
    value = np.inf if field == "state" else np.nan
    model = MATTAR("PINPolicy", Poison(make_team_vec_env(TASK, n_envs=2), field, at=3, value=value), **NO_REP)
    before = snapshot(model)
    with pytest.raises(NonFiniteError, match=message):
        model.learn(400)
    assert_unchanged(model, before)
    assert model._n_updates == 0
    assert_buffer_clean(model.get_task_buffer(TASK))
    # the model is left consistent: running episodes restart, and it trains on once the env is sane
    assert model._runners[TASK].last_obs is None


@pytest.mark.parametrize(
    ("fault", "error", "message"),
    [
        ("nan_obs", NonFiniteError, r"task 'faulty/nan_obs': observation at step 3 of agent 'agent_1' is nan"),
        ("inf_reward", NonFiniteError, r"rewards of step 3 are not finite: \{'agent_0': inf, 'agent_1': inf\}"),
        ("nan_state", NonFiniteError, r"task 'faulty/nan_state': state at step 3 is nan"),
        ("mask_minus_one", TaskContractError, r"action mask at step 3 of agent 'agent_1' holds -1 for action 1: .* 0 .* or 1"),
        ("mask_zero", TaskContractError, r"action mask at step 3 of agent 'agent_1' has no available action"),
        ("reward_missing", TaskContractError, r"rewards of step 3 leave out agents \['agent_1'\]"),
        ("state_none", TaskContractError, r"state\(\) returned None \(step 3\)"),
        ("stranger", TaskContractError, r"agents \['agent_9'\] that are not in possible_agents"),
    ],
)
def test_team_env_names_the_agent_and_step_of_a_broken_contract(fault, error, message):
    with pytest.raises(error, match=message):
        run_faulty(fault)


def test_non_finite_phase1_data_stops_before_the_explainer_trains():
    model = MATTAR("PINPolicy", Poison(make_team_vec_env(TASK, n_envs=2), "obs", at=7), **FAST)
    before = snapshot(model)
    with pytest.raises(NonFiniteError, match=r"next_obs of agent 1 is nan returned by random-policy collection step 7 \("):
        model.learn(100)
    assert_unchanged(model, before)
    assert not model.representation_ready


def test_non_finite_adapt_data_registers_nothing(trained):
    poisoned = Poison(make_team_vec_env("mattar/Spread-3-v0", n_envs=2), "reward", at=2)
    before = snapshot(trained)
    with pytest.raises(NonFiniteError, match="reward is nan returned by random-policy collection step 2"):
        trained.adapt(poisoned, steps=50)
    assert_unchanged(trained, before)
    assert "mattar/Spread-3-v0" not in trained.task_ids


def test_non_finite_transition_data_is_refused(trained):
    data = collect_random_transitions(make_team_vec_env(TASK, n_envs=2), 20, seed=0)
    data.next_state[4, 0] = np.inf
    with pytest.raises(NonFiniteError, match=r"TransitionData\('mattar/Spread-2-v0'\).next_state is inf"):
        type(data)(**vars(data))


# -- 1. non-finite losses: checked before backward / step -------------------------------------------------
@pytest.fixture(scope="module")
def trained():
    model = MATTAR("PINPolicy", TASK, **FAST)
    model.learn(400)
    return model


def test_non_finite_td_loss_leaves_the_policy_unchanged(trained):
    buffer = trained.get_task_buffer(TASK)
    saved = buffer.data["reward"].copy()
    buffer.data["reward"][:] = np.inf  # as if huge rewards had overflowed
    before = snapshot(trained)
    updates = trained._n_updates
    try:
        with pytest.raises(NonFiniteError, match=r"TD loss is (nan|inf) at update \d+ \(tasks \['mattar/Spread-2-v0'\]\)"):
            trained.train(2)
    finally:
        buffer.data["reward"][:] = saved
    assert_unchanged(trained, before)
    assert trained._n_updates == updates
    assert all(p.grad is None for p in trained.policy.parameters())


def test_non_finite_explainer_loss_leaves_the_explainer_unchanged(trained):
    data = collect_random_transitions(make_team_vec_env(TASK, n_envs=2), 64, seed=0)
    data.reward[:] = np.float32(1e30)  # finite data whose squared error overflows
    before = {k: v.clone() for k, v in trained.explainer.state_dict().items()}
    z = {TASK: trained.get_task(TASK).z}
    with pytest.raises(NonFiniteError, match=r"representation explainer's loss is inf at phase-1 update 1"):
        train_explainer(trained.explainer, {TASK: data}, z, n_updates=3, batch_size=8)
    assert all(th.equal(v, trained.explainer.state_dict()[k]) for k, v in before.items())


def test_non_finite_mu_objective_stops_inference(trained):
    data = collect_random_transitions(make_team_vec_env("mattar/Spread-3-v0", n_envs=2), 64, seed=0)
    data.reward[:] = np.float32(1e30)  # finite data whose squared error overflows
    sources = {TASK: trained.get_task(TASK).z}
    before = {k: v.clone() for k, v in trained.explainer.state_dict().items()}
    with pytest.raises(NonFiniteError, match=r"task-representation objective is inf at inference step 1 of task"):
        fit_task_weights(trained.explainer, data, sources, n_updates=5)
    assert all(th.equal(v, trained.explainer.state_dict()[k]) for k, v in before.items())


def test_nan_lambda_h_is_refused(trained):
    data = collect_random_transitions(make_team_vec_env("mattar/Spread-3-v0", n_envs=2), 64, seed=0)
    with pytest.raises(ValueError, match=r"lambda_h must be a finite number, got nan"):
        fit_task_weights(trained.explainer, data, {TASK: trained.get_task(TASK).z}, lambda_h=float("nan"))


# -- 6. action masks and broken task contracts -----------------------------------------------------------
def test_mask_value_minus_one_from_a_vec_env_stops_learn():
    model = MATTAR("PINPolicy", Poison(make_team_vec_env(TASK, n_envs=2), "action_mask", at=2, value=-1), **NO_REP)
    before = snapshot(model)
    with pytest.raises(TaskContractError, match=r"action_mask of agent 1 \(env copy 0\) holds -1 for action 0"):
        model.learn(200)
    assert_unchanged(model, before)


def test_all_zero_mask_from_a_vec_env_is_not_stored():
    model = MATTAR("PINPolicy", Poison(make_team_vec_env(TASK, n_envs=2), "action_mask", at=4, value=0), **NO_REP)
    with pytest.raises(TaskContractError, match=r"agent 1 has no available action after step 4"):
        model.learn(200)
    assert_buffer_clean(model.get_task_buffer(TASK))


def test_unequal_rewards_are_reported_at_the_first_step_with_rewards():
    # documented: rewards exist only once the env steps, so the check runs at the first step, not in MATTAR()
    from tests.test_team_env import TinyEnv

    model = MATTAR("PINPolicy", TeamEnv(TinyEnv(unequal_rewards=True)), **{**NO_REP, "n_envs": 1})
    before = snapshot(model)
    with pytest.raises(TaskContractError, match="agents received different rewards"):
        model.learn(10)
    assert_unchanged(model, before)


# -- 6. predict / evaluate / register_task arguments ---------------------------------------------------
def test_predict_rejects_a_mask_of_the_wrong_batch(trained):
    obs = trained.get_task_env(TASK).reset()
    bad = {"obs": obs["obs"], "state": obs["state"], "action_mask": obs["action_mask"][:1]}
    with pytest.raises(ValueError, match=r"action_mask has shape \(1, 2, 5\), expected \[2, 2, 5\]"):
        trained.predict(bad, task_id=TASK)


def test_predict_rejects_a_z_of_the_wrong_size(trained):
    obs = trained.get_task_env(TASK).reset()
    with pytest.raises(ValueError, match=r"z must have shape \(32,\) \(task_rep_dim\), got \(5,\)"):
        trained.predict(obs, task_id=TASK, z=np.zeros(5))
    with pytest.raises(ValueError, match=r"z must have shape \(32,\)"):
        trained.evaluate(TASK, n_episodes=1, z=np.zeros(7))


def test_predict_rejects_non_finite_observations(trained):
    obs = trained.get_task_env(TASK).reset()
    obs["obs"][1, 0, 2] = np.nan
    with pytest.raises(NonFiniteError, match=r"observation 'obs' of agent 0 is nan \(at index \(1, 0, 2\)\)"):
        trained.predict(obs, task_id=TASK)


def test_predict_rejects_a_mask_without_available_action(trained):
    obs = trained.get_task_env(TASK).reset()
    obs["action_mask"] = obs["action_mask"].copy()
    obs["action_mask"][0, 1] = 0
    with pytest.raises(ValueError, match=r"'action_mask' of agent 1 \(env copy 0\) has no available action"):
        trained.predict(obs, task_id=TASK)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: np.zeros((5, 5, 5)), r"has shape \(5, 5, 5\), expected shape \(2, 2, 65\) \(.*agents, state_dim\]: 64 GRU"),
        (lambda s: s[0, 0], r"has shape \(65,\), expected shape \(2, 2, 65\)"),
        (lambda s: "zeros", r"state \(the recurrent state the previous predict call returned.*\) is a str"),
        (set_at((1, 0, 3), np.nan), r"state \(.*\) is nan at index \(1, 0, 3\): a recurrent state is finite"),
        (set_at((1, 0, 3), 1e30), r"holds 1e\+30 at index \(1, 0, 3\): GRU state values lie in \[-1, 1\]"),
        (set_at((0, 1, 64), 1e30), r"previous action code 1e\+30 at index \(0, 1, 64\): codes are whole numbers in \[0, 5\]"),
        (set_at((0, 1, 64), 2.5), r"previous action code 2.5 at index \(0, 1, 64\)"),
    ],
)
def test_predict_checks_the_recurrent_state(trained, change, message):
    obs = trained.get_task_env(TASK).reset()
    _, state = trained.predict(obs, task_id=TASK, deterministic=False)
    assert state.shape == (2, 2, 65)
    trained.predict(obs, state=state, task_id=TASK)  # the state predict returns is accepted
    before, steps, rng = snapshot(trained), trained.num_timesteps, trained._rng.bit_generator.state
    with pytest.raises(ValueError, match=message):
        trained.predict(obs, state=change(state), task_id=TASK, deterministic=False)
    assert_unchanged(trained, before)
    assert trained.num_timesteps == steps and trained._rng.bit_generator.state == rng


def test_reward_that_is_not_a_number_stops_learn_before_anything_changes():
    from tests.test_team_env import RewardEnv

    model = MATTAR("PINPolicy", TeamEnv(RewardEnv("1.0")), **{**NO_REP, "n_envs": 1})
    before = snapshot(model)
    with pytest.raises(TaskContractError, match=r"task 'tiny': the reward of agent 'agent_1' at step 1 is the string '1.0'"):
        model.learn(10)
    assert_unchanged(model, before)
    assert model.num_timesteps == 0 and model._n_updates == 0


def test_register_task_rejects_non_finite_z(trained):
    layout = trained.get_task(TASK).layout
    with pytest.raises(NonFiniteError, match="z of task 'new' is nan"):
        trained.register_task("new", np.full(32, np.nan), layout=layout)
    assert "new" not in trained.task_ids


def test_edited_hyperparameter_in_a_saved_file_is_refused(trained, tmp_path):
    trained.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as a, zipfile.ZipFile(tmp_path / "edited.zip", "w") as b:
        for name in a.namelist():
            content = a.read(name)
            if name == "data":
                data = json.loads(content)
                data["gamma"] = "abc"
                content = json.dumps(data).encode()
            b.writestr(name, content)
    with pytest.raises(ValueError, match=r"gamma must be a number in \[0, 1\] \(the discount factor\), got 'abc'"):
        MATTAR.load(tmp_path / "edited.zip")


# -- 4. hyperparameters: every public one, with the allowed range in the message ---------------------------
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_grad_norm": -1}, r"max_grad_norm must be a number > 0 \(inf allowed\) \(inf: no clipping\), got -1"),
        ({"max_grad_norm": 0.0}, r"max_grad_norm must be a number > 0"),
        ({"buffer_size": 3, "batch_size": 4}, r"buffer_size=3 is smaller than batch_size=4: .*no update would ever happen"),
        (
            {"gradient_steps": 0},
            r"gradient_steps must be a number > 0 \(updates per collected episode, e.g. 0.5 or 2\), got 0",
        ),
        ({"gradient_steps": -1.0}, r"gradient_steps must be a number > 0"),
        ({"batch_size": 0}, r"batch_size must be an int >= 1 \(episodes sampled per task per update\), got 0"),
        ({"target_update_interval": 0}, r"target_update_interval must be an int >= 1"),
        ({"gamma": 1.5}, r"gamma must be a number in \[0, 1\] \(the discount factor\), got 1.5"),
        ({"gamma": -0.5}, r"gamma must be a number in \[0, 1\]"),
        ({"gamma": "abc"}, r"gamma must be a number in \[0, 1\].*got 'abc'"),
        ({"exploration_initial_eps": 2.0}, r"exploration_initial_eps must be a number in \[0, 1\], got 2.0"),
        ({"exploration_final_eps": -0.1}, r"exploration_final_eps must be a number in \[0, 1\]"),
        ({"exploration_steps": -5}, r"exploration_steps must be an int >= 0"),
        ({"phase1_kwargs": {"updates": -1}}, r"phase1_kwargs\['updates'\] must be an int >= 1"),
        ({"phase1_kwargs": {"batch_size": 0}}, r"phase1_kwargs\['batch_size'\] must be an int >= 1"),
        ({"phase1_kwargs": {"steps": 0}}, r"phase1_kwargs\['steps'\] must be an int >= 1"),
        ({"phase1_kwargs": {"learning_rate": 0.0}}, r"phase1_kwargs\['learning_rate'\] must be a number > 0"),
        ({"transfer_kwargs": {"lambda_h": float("nan")}}, r"transfer_kwargs\['lambda_h'\] must be a finite number .*got nan"),
        ({"phase1_kwargs": {"lambda1": -1.0}}, r"phase1_kwargs\['lambda1'\] must be a number >= 0"),
        ({"phase1_kwargs": {"lambda2": float("inf")}}, r"phase1_kwargs\['lambda2'\] must be a number >= 0"),
        ({"transfer_kwargs": {"lambda_loc": -0.5}}, r"transfer_kwargs\['lambda_loc'\] must be a number >= 0"),
        ({"phase1_kwargs": {"step": 10}}, r"phase1_kwargs has no setting \['step'\]; its settings are"),
        ({"learning_rate": -1e-3}, r"learning_rate must be a number >= 0 \(or a schedule"),
        ({"learning_rate": "fast"}, r"learning_rate must be a number >= 0"),
        ({"transfer_kwargs": {"updates": 0}}, r"transfer_kwargs\['updates'\] must be an int >= 1"),
        ({"transfer_kwargs": {"learning_rate": -1.0}}, r"transfer_kwargs\['learning_rate'\] must be a number > 0"),
        ({"n_envs": 0}, r"n_envs must be an int >= 1"),
        ({"buffer_size": 2.5}, r"buffer_size must be an int >= 1 \(episodes kept per task\), got 2.5"),
        ({"task_rep": "random"}, r"task_rep must be one of \('learned', 'zero'\), got 'random'"),
        ({"use_task_rep": "yes"}, r"use_task_rep must be True or False, got 'yes'"),
        ({"task_rep_dim": 0}, r"task_rep_dim must be an int >= 1"),
        ({"obs_dtype": "float64"}, r"obs_dtype must be one of \('float32', 'float16'\)"),
        ({"vec_env_cls": int}, r"vec_env_cls must be a VecEnv class"),
        ({"env_kwargs": [1]}, r"env_kwargs must be a dict or None, got list"),
        ({"stats_window_size": 0}, r"stats_window_size must be an int >= 1"),
        ({"verbose": 5}, r"verbose must be an int in \[0, 2\], got 5"),
        ({"seed": -1}, r"seed must be an int >= 0, got -1"),
    ],
)
def test_constructor_rejects(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MATTAR("PINPolicy", TASK, **{**FAST, **kwargs})


def test_adapt_rejects_negative_n_updates(trained):
    before = snapshot(trained)
    with pytest.raises(ValueError, match=r"n_updates must be an int >= 1 \(steps on mu\), got -1"):
        trained.adapt("mattar/Spread-3-v0", steps=50, n_updates=-1)
    with pytest.raises(ValueError, match=r"n_updates must be an int >= 1.*got 0"):
        trained.adapt("mattar/Spread-3-v0", steps=50, n_updates=0)
    assert_unchanged(trained, before)
    assert "mattar/Spread-3-v0" not in trained.task_ids


def test_adapt_rejects_fractional_steps(trained):
    before = snapshot(trained)
    with pytest.raises(ValueError, match=r"steps must be an int >= 1 \(random-policy env steps to collect\), got 2.5"):
        trained.adapt("mattar/Spread-3-v0", steps=2.5)
    assert_unchanged(trained, before)


def test_methods_reject_bad_counts(trained):
    before = snapshot(trained)
    with pytest.raises(ValueError, match=r"gradient_steps must be an int >= 0 \(updates to run\), got -1"):
        trained.train(-1)
    with pytest.raises(ValueError, match=r"batch_size must be an int >= 1, got 0"):
        trained.train(1, batch_size=0)
    with pytest.raises(ValueError, match=r"n_episodes must be an int >= 1 \(episodes per task\), got 0"):
        trained.evaluate(TASK, n_episodes=0)
    with pytest.raises(ValueError, match=r"total_timesteps must be an int >= 0.*got -5"):
        trained.learn(-5)
    assert_unchanged(trained, before)


class PlainParallelEnv(ParallelEnv):
    """A batched family's env behind the plain PettingZoo API (so it counts as one env instance)."""

    metadata = {"name": "plain", "render_modes": []}

    def __init__(self, env: ParallelEnv) -> None:
        self.env = env
        self.possible_agents, self.layout, self.episode_limit = env.possible_agents, env.layout, env.episode_limit
        self.task_id, self.state_space = f"plain/{env.task_id}", env.state_space

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> spaces.Space:
        return self.env.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        return self.env.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        return self.env.step(actions)

    def state(self) -> np.ndarray:
        return self.env.state()


def test_adapt_on_a_pettingzoo_env_instance_uses_it_alone(trained):
    # n_envs=2 in the model; a single PettingZoo env instance cannot be copied, so adapt() collects from it alone
    from sb3_mattar.envs import make_parallel_env

    assert trained.n_envs == 2
    rep = trained.adapt(PlainParallelEnv(make_parallel_env("mattar/Spread-3-v0")), steps=20, n_updates=2)
    assert rep.task_id == "plain/mattar/Spread-3-v0" and set(rep.weights) == {TASK}
