"""One env instance works everywhere at the defaults: the constructor, learn(env=), adapt, infer, evaluate."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mattar import MATTAR, TeamEnv, TeamVecEnv
from sb3_mattar.common.vec_env import EnvCopyError, copy_env, make_team_vec_env
from tests._user_env import Rendezvous, Uncopyable

# a tiny phase 1 and policy phase; everything about envs (n_envs=8 included) stays at the defaults
SMALL = {"phase1_kwargs": {"steps": 200, "updates": 5}, "batch_size": 4, "buffer_size": 40, "seed": 0}


def test_team_env_instance_at_the_defaults_gets_copies_and_learns(capsys):
    env = TeamEnv(Rendezvous(n_agents=3))
    model = MATTAR("PINPolicy", env, verbose=1, **SMALL)
    assert "TeamEnv instance: your env and 7 copies made with copy.deepcopy" in capsys.readouterr().out
    vec_env = model.get_task_env("rendezvous")
    assert isinstance(vec_env, DummyVecEnv) and vec_env.num_envs == 8 == model.n_envs
    copies = [e.unwrapped for e in vec_env.envs]
    assert copies[0] is env and len({id(c.parallel_env) for c in copies}) == 8, "the copies must be independent"
    model.learn(300)
    assert model.num_timesteps >= 300 and model.representation_ready
    # the copies are seeded apart: their episodes differ
    starts = {tuple(np.round(o, 3).ravel()) for o in vec_env.reset()["state"]}
    assert len(starts) > 1
    result = model.evaluate(TeamEnv(Rendezvous(n_agents=3)), n_episodes=4)
    assert result["n_episodes"] == 4


def test_parallel_env_instance_learn_env_adapt_and_infer():
    model = MATTAR("PINPolicy", Rendezvous(n_agents=2), **SMALL)
    assert model.get_task_env("rendezvous").num_envs == 8
    model.learn(200)
    # an unseen team size given as one PettingZoo instance, then fine-tuned with learn(env=instance)
    unseen = TeamEnv(Rendezvous(n_agents=3), task_id="rendezvous-3")
    rep = model.infer_task_representation(unseen, steps=200, n_updates=5)
    assert rep.task_id == "rendezvous-3" and "rendezvous-3" not in model.task_registry
    rep = model.adapt(unseen, steps=200, n_updates=5)
    assert set(rep.weights) == {"rendezvous"} and "rendezvous-3" in model.task_registry
    model.learn(100, env=unseen)
    assert model.training_task_ids == ["rendezvous-3"] and model.n_envs == 8


def test_an_env_that_cannot_be_copied_runs_alone_with_a_note(capsys):
    with pytest.raises(EnvCopyError, match="cannot copy the TeamEnv instance .*pass n_envs=1"):
        make_team_vec_env(TeamEnv(Uncopyable()), n_envs=2)
    model = MATTAR("PINPolicy", TeamEnv(Uncopyable()), verbose=1, **SMALL)
    out = capsys.readouterr().out
    assert "cannot copy the TeamEnv instance (TypeError: this env holds a simulator handle): it runs as one env" in out
    assert model.n_envs == 1
    model.learn(100)
    assert model.num_timesteps >= 100


def test_copy_env_rebuilds_a_gym_make_result_from_its_spec():
    env = gym.make("mattar/Navigation-v0", goal=(12, 10))
    copied, how = copy_env(env)
    assert how.startswith("gym.make('mattar/Navigation-v0'") and copied is not env
    assert copied.task_id == env.task_id == "mattar/Navigation-v0?goal=12,10"


def test_adapt_to_gym_make_with_a_goal_at_the_defaults(capsys):
    sources = ["mattar/Navigation-3-v0", "mattar/Navigation-4-v0"]
    model = MATTAR("PINPolicy", sources, **SMALL)
    model.learn(200)
    unseen = gym.make("mattar/Navigation-v0", goal=(12, 10))
    model.verbose = 1
    rep = model.adapt(unseen, steps=400, n_updates=10)
    out = capsys.readouterr().out
    assert "8 fresh copies of its task in one TeamVecEnv" in out and "Transfer: inferring mu over 2 sources" in out
    assert rep.task_id == "mattar/Navigation-v0?goal=12,10" and rep.task_id in model.task_registry
    assert abs(sum(rep.weights.values()) - 1) < 1e-5
    result = model.evaluate(unseen, n_episodes=8)
    assert result["task_id"] == rep.task_id and result["n_episodes"] == 8
    # the env handed in is left as it was given: a TeamEnv the user can still step
    obs, _ = unseen.reset(seed=0)
    assert obs in unseen.observation_space


def test_team_vec_env_from_a_team_env_keeps_what_it_changed():
    # a TeamEnv with its own episode limit is not what the batched core runs: it is copied as it is
    env = TeamEnv(gym.make("mattar/Spread-3-v0").unwrapped.parallel_env, episode_limit=5)
    vec_env = make_team_vec_env(env, n_envs=3)
    assert not isinstance(vec_env, TeamVecEnv) and vec_env.get_attr("episode_limit") == [5, 5, 5]
    plain = make_team_vec_env(gym.make("mattar/Spread-3-v0"), n_envs=3)
    assert isinstance(plain, TeamVecEnv) and plain.num_envs == 3
    with pytest.raises(ValueError, match="n_envs must be >= 1, got 0"):
        make_team_vec_env("mattar/Spread-3-v0", n_envs=0)
