"""TeamVecEnv and make_team_vec_env: SB3 VecEnv semantics, consistency with TeamEnv, dispatch."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import sb3_mattar  # noqa: F401
from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.team_env import TaskContractError, TeamEnv
from sb3_mattar.common.vec_env import TeamVecEnv, get_layout, make_team_vec_env
from sb3_mattar.envs import make_parallel_env


def _random_valid(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniformly random available action per row of ``mask [..., n_actions]``."""
    p = mask.astype(np.float64)
    cum = (p / p.sum(-1, keepdims=True)).cumsum(-1)
    return (cum > rng.random(cum.shape[:-1])[..., None]).argmax(-1)


@pytest.mark.parametrize("task", ["mattar/Spread-3-v0", "mattar/Gather-2-v0", "mattar/Navigation-4-v0"])
def test_vec_env_follows_single_envs(task):
    """Copy i seeded with seed+i steps exactly like a TeamEnv reset with seed+i, across auto-resets."""
    n_envs, seed = 3, 11
    vec = make_team_vec_env(task, n_envs=n_envs, seed=seed)
    assert isinstance(vec, TeamVecEnv)
    singles = [gym.make(task) for _ in range(n_envs)]
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    obs = vec.reset()
    rng = np.random.default_rng(0)
    returns, lengths, n_done = np.zeros(n_envs), np.zeros(n_envs, int), 0
    for _ in range(130):
        for i in range(n_envs):
            for key in obs:
                np.testing.assert_array_equal(obs[key][i], single_obs[i][key])
        actions = _random_valid(obs["action_mask"], rng)
        obs, rewards, dones, infos = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, terminated, truncated, info = env.step(actions[i])
            returns[i] += r
            lengths[i] += 1
            assert rewards[i] == pytest.approx(r)
            assert dones[i] == (terminated or truncated)
            assert infos[i]["TimeLimit.truncated"] == (truncated and not terminated)
            if dones[i]:
                n_done += 1
                for key in o:
                    np.testing.assert_array_equal(infos[i]["terminal_observation"][key], o[key])
                assert infos[i]["is_success"] == info["is_success"]
                assert infos[i]["episode"]["r"] == pytest.approx(returns[i])
                assert infos[i]["episode"]["l"] == lengths[i]
                returns[i], lengths[i] = 0.0, 0
                o, _ = env.reset()
            else:
                assert "episode" not in infos[i] and "terminal_observation" not in infos[i]
            single_obs[i] = o
    assert n_done >= n_envs  # the comparison crossed episode ends


def test_vec_env_attributes_and_spaces():
    vec = make_team_vec_env("mattar/Spread-5-v0", n_envs=4, seed=0)
    env = gym.make("mattar/Spread-5-v0")
    assert vec.observation_space == env.observation_space and vec.action_space == env.action_space
    assert vec.get_attr("layout") == [env.layout] * 4
    assert vec.get_attr("episode_limit") == [50] * 4
    assert vec.get_attr("task_id", indices=[1]) == ["mattar/Spread-5-v0"]
    assert get_layout(vec) == env.layout
    assert vec.env_is_wrapped(Monitor) == [True] * 4
    obs = vec.reset()
    assert obs["obs"].shape == (4, 5, env.layout.obs_dim) and obs["action_mask"].dtype == np.int8
    masks = vec.env_method("action_masks")
    np.testing.assert_array_equal(np.stack(masks), obs["action_mask"].astype(bool))
    with pytest.raises(AttributeError):
        vec.get_attr("no_such_attribute")


def test_vec_env_rejects_unavailable_actions():
    vec = make_team_vec_env("mattar/Spread-2-v0", n_envs=2, seed=0)
    vec.reset()
    vec.env_method("set_positions", [[0, 0], [3, 3]], indices=[1])
    vec._observe()
    with pytest.raises(TaskContractError, match=r"action 1 of agent 0 in env 1 is outside its action mask"):
        vec.step(np.array([[0, 0], [1, 0]]))


def test_vec_env_seeding_is_reproducible():
    a, b = (make_team_vec_env("mattar/Gather-5-v0", n_envs=2) for _ in range(2))
    a.seed(3)
    b.seed(3)
    np.testing.assert_array_equal(a.reset()["state"], b.reset()["state"])
    a.seed(4)
    assert not np.array_equal(a.reset()["state"], b.reset()["state"])


# -- make_team_vec_env dispatch -----------------------------------------------------------------
def test_dispatch_id_with_vec_env_cls_uses_monitored_team_envs():
    vec = make_team_vec_env("mattar/Spread-2-v0", n_envs=2, seed=0, vec_env_cls=DummyVecEnv)
    assert isinstance(vec, DummyVecEnv) and all(isinstance(e, Monitor) for e in vec.envs)
    assert get_layout(vec).n_agents == 2
    obs, rng = vec.reset(), np.random.default_rng(0)
    for _ in range(50):  # Spread-2 truncates at 50 steps at the latest
        obs, _, dones, infos = vec.step(_random_valid(obs["action_mask"], rng))
        if dones.any():
            break
    assert dones.any() and all("episode" in info for info, done in zip(infos, dones, strict=True) if done)


def test_dispatch_mpe_id_gives_dummy_vec_env():
    vec = make_team_vec_env("mattar/MPE2Spread-3-v0", n_envs=2, seed=0)
    assert isinstance(vec, DummyVecEnv)
    assert vec.reset()["obs"].shape == (2, 3, 14)


def test_dispatch_instances():
    env = gym.make("mattar/Gather-3-v0")
    vec = make_team_vec_env(env, seed=1)
    assert isinstance(vec, DummyVecEnv) and vec.envs[0].unwrapped is env
    # several copies of one of our families' envs: its core spawned, all stepped in one numpy call
    vec = make_team_vec_env(env, n_envs=2)
    assert isinstance(vec, TeamVecEnv) and vec.num_envs == 2 and vec.task_id == env.task_id
    assert make_team_vec_env(vec) is vec
    mpe = make_parallel_env("mattar/MPE2Spread-2-v0")
    vec = make_team_vec_env(mpe)
    assert isinstance(vec.envs[0].unwrapped, TeamEnv) and vec.envs[0].unwrapped.parallel_env is mpe
    spread = make_parallel_env("mattar/Spread-4-v0")
    vec = make_team_vec_env(spread, n_envs=3)
    assert isinstance(vec, TeamVecEnv) and vec.num_envs == 3


def test_dispatch_rejects_other_things():
    with pytest.raises(TypeError, match="make_team_vec_env got int; it accepts"):
        make_team_vec_env(3)
    with pytest.raises(TypeError, match="'CartPole-v1' does not make a TeamEnv"):
        make_team_vec_env("CartPole-v1")
    cartpole: VecEnv = make_vec_env("CartPole-v1", n_envs=1)
    with pytest.raises(TypeError, match="expected a VecEnv with TeamEnv spaces"):
        make_team_vec_env(cartpole)


def test_sb3_make_vec_env_on_our_ids():
    vec = make_vec_env("mattar/Spread-4-v0", n_envs=2, seed=0)
    assert get_layout(vec).n_agents == 4
    assert vec.reset()["obs"].shape == (2, 4, get_layout(vec).obs_dim)


def test_get_layout_on_envs_and_fallback():
    env = gym.make("mattar/Gather-6-v0")
    assert get_layout(env) == get_layout(env.parallel_env) == env.layout
    plain = DummyVecEnv([lambda: PlainTeamSpaces()])
    with pytest.warns(UserWarning, match="cannot transfer across team sizes"):
        layout = get_layout(plain)
    assert (layout.n_agents, layout.own_width, layout.state_global, layout.n_actions) == (2, 3, 4, 5)
    with pytest.raises(TypeError, match="cannot find an entity layout on DummyVecEnv"):
        get_layout(make_vec_env("CartPole-v1"))


class PlainTeamSpaces(gym.Env):
    """A gymnasium env with team spaces but no layout attribute."""

    def __init__(self) -> None:
        from sb3_mattar.common.team_env import team_spaces

        self.observation_space, self.action_space = team_spaces(EntityLayout.flat(2, 3, 4, 5))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_reset_options_reach_the_copies():
    vec = make_team_vec_env("mattar/Spread-2-v0", n_envs=2)
    vec.set_options({"agents": [[0, 0], [5, 5]], "landmarks": [[0, 5], [5, 0]]})
    state = vec.reset()["state"].reshape(2, 4, 3)
    np.testing.assert_allclose(state[:, :, 1:] * 20, [[[0, 0], [5, 5], [0, 5], [5, 0]]] * 2)
    assert not np.allclose(vec.reset()["state"], state.reshape(2, -1))  # options are used once


class RandomValidModel:
    """Just enough of an SB3 model for evaluate_policy: random available actions."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return _random_valid(obs["action_mask"], self.rng), None


def test_sb3_evaluate_policy_reads_monitor_episodes():
    from stable_baselines3.common.evaluation import evaluate_policy

    vec = make_team_vec_env("mattar/Navigation-3-v0", n_envs=4, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. "not wrapped with a Monitor wrapper"
        returns, lengths = evaluate_policy(RandomValidModel(), vec, n_eval_episodes=8, return_episode_rewards=True)
    assert len(returns) == len(lengths) == 8
    assert all(1 <= length <= 16 for length in lengths) and all(-16 <= r < 1 for r in returns)
