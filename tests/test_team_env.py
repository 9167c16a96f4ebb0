"""TeamEnv: gymnasium/SB3 checks over every family, and each task-contract error."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo import ParallelEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_mattar  # noqa: F401
from sb3_mattar.common.layout import EntityGroup, EntityLayout
from sb3_mattar.common.team_env import TaskContractError, TeamEnv
from sb3_mattar.envs import make_parallel_env

CHECKED_TASKS = [
    "mattar/Spread-2-v0",
    "mattar/Spread-9-v0",
    "mattar/Gather-4-v0",
    "mattar/Gather-15-v0",
    "mattar/Navigation-1-v0",
    "mattar/MPESpread-3-v0",
]


class TinyEnv(ParallelEnv):
    """A hand-written cooperative task whose faults can be switched on.

    :param n_agents: number of agents.
    :param obs_width: width of each observation.
    :param masks: where action masks come from: None, "obs", "info" or "method"; agents'
        action 2 is never available.
    :param vanish_at: step after which agent_1 leaves the episode.
    :param unequal_rewards: give agent_0 a different reward.
    :param limit: episode length.
    """

    metadata = {"name": "tiny", "render_modes": []}

    def __init__(
        self,
        n_agents: int = 2,
        obs_width: int = 3,
        masks: str | None = None,
        vanish_at: int | None = None,
        unequal_rewards: bool = False,
        limit: int = 5,
        wrong_obs_width: int | None = None,
    ) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.obs_width, self.masks, self.vanish_at = obs_width, masks, vanish_at
        self.unequal_rewards, self.episode_limit, self.wrong_obs_width = unequal_rewards, limit, wrong_obs_width
        box = spaces.Box(-10, 10, (obs_width,), np.float32)
        self._obs_space = spaces.Dict({"observation": box, "action_mask": spaces.MultiBinary(3)}) if masks == "obs" else box
        self._act_space = spaces.Discrete(3)
        self.state_space = spaces.Box(-10, 10, (4,), np.float32)
        self.t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def _obs(self) -> tuple[dict[str, Any], dict[str, Any]]:
        mask = np.array([1, 1, 0], dtype=np.int8)
        width = self.wrong_obs_width or self.obs_width
        obs = {a: np.full(width, self.t + i + 1, np.float32) for i, a in enumerate(self.agents)}
        if self.masks == "obs":
            obs = {a: {"observation": o, "action_mask": mask} for a, o in obs.items()}
        infos = {a: ({"action_mask": mask} if self.masks == "info" else {}) for a in self.agents}
        return obs, infos

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._obs()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        self.last_actions = dict(actions)
        self.t += 1
        rewards = dict.fromkeys(self.agents, 1.0)
        if self.unequal_rewards:
            rewards["agent_0"] = 2.0
        done = self.t >= self.episode_limit
        terms = dict.fromkeys(self.agents, False)
        truncs = dict.fromkeys(self.agents, done)
        if self.vanish_at is not None and self.t == self.vanish_at and not done:
            terms["agent_1"] = True
        obs, infos = self._obs()
        self.agents = [] if done else [a for a in self.agents if not terms[a]]
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        return np.full(4, self.t, np.float32)


class RewardEnv(TinyEnv):
    """agent_1 gets ``reward`` at every step (agent_0 gets 1.0)."""

    def __init__(self, reward: Any, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.reward = reward

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terms, truncs, infos = super().step(actions)
        return obs, {**rewards, "agent_1": self.reward}, terms, truncs, infos


class ReshapingEnv(TinyEnv):
    """agent_1's observation of width 6 comes as shape (2, 3) from step ``at`` on."""

    def __init__(self, at: int = 2) -> None:
        super().__init__(obs_width=6)
        self.at = at

    def _obs(self) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, infos = super()._obs()
        if self.t >= self.at and "agent_1" in obs:
            obs["agent_1"] = obs["agent_1"].reshape(2, 3)
        return obs, infos


class NoStateEnv(TinyEnv):
    state = ParallelEnv.state


class MethodMaskEnv(TinyEnv):
    """Masks from an ``action_mask(agent)`` method."""

    def action_mask(self, agent: str) -> np.ndarray:
        return np.array([1, 1, 0], dtype=np.int8)


def tiny_layout(n_agents: int = 2, own: int = 1, other: int = 1) -> EntityLayout:
    return EntityLayout(
        n_agents=n_agents,
        own_width=own,
        obs_groups=(EntityGroup("ally", n_agents - 1, other),),
        state_groups=(EntityGroup("agent", n_agents, 2),),
        n_basic_actions=3,
    )


# -- spaces and checkers ------------------------------------------------------------------------
@pytest.mark.parametrize("task", CHECKED_TASKS)
def test_gymnasium_and_sb3_check_env(task):
    # the checkers sample actions without masks: let unavailable actions be no-ops
    env = gym.make(task, invalid_action="noop")
    assert isinstance(env, TeamEnv)
    gym_check_env(env, skip_render_check=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True, skip_render_check=True)
    # the team observation is [n_agents, obs_dim] by design (the policy reads it per agent)
    unexpected = [str(w.message) for w in caught if "unconventional shape" not in str(w.message)]
    assert unexpected == []


@pytest.mark.parametrize("task", CHECKED_TASKS)
def test_spaces_follow_the_layout(task):
    env = gym.make(task)
    layout = env.layout
    assert env.observation_space["obs"].shape == (layout.n_agents, layout.obs_dim)
    assert env.observation_space["state"].shape == (layout.state_dim,)
    assert env.observation_space["action_mask"].shape == (layout.n_agents, layout.n_actions)
    assert env.action_space.nvec.tolist() == [layout.n_actions] * layout.n_agents
    assert (env.n_agents, env.n_actions) == (layout.n_agents, layout.n_actions)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info == {}


@pytest.mark.parametrize("task", CHECKED_TASKS)
def test_episode_ends_with_success_flag_and_random_valid_actions(task):
    env = gym.make(task)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    for t in range(1, env.episode_limit + 1):  # noqa: B007  (t is read after the loop)
        actions = [rng.choice(np.flatnonzero(m)) for m in obs["action_mask"]]
        obs, reward, terminated, truncated, info = env.step(actions)
        assert isinstance(reward, float)
        if terminated or truncated:
            break
        assert "is_success" not in info
    assert terminated or truncated
    assert terminated != truncated
    assert isinstance(info["is_success"], bool)
    assert truncated == (t == env.episode_limit and not info["is_success"])


def test_fast_path_matches_the_pettingzoo_env():
    """TeamEnv drives our families' cores directly; it must agree with the PettingZoo dict API."""
    team = TeamEnv(make_parallel_env("mattar/Spread-4-v0"))
    generic = TeamEnv(make_parallel_env("mattar/Spread-4-v0"))
    generic._core = None  # force the generic PettingZoo path
    rng = np.random.default_rng(0)
    (obs_a, _), (obs_b, _) = team.reset(seed=5), generic.reset(seed=5)
    for _ in range(120):
        for key in obs_a:
            np.testing.assert_array_equal(obs_a[key], obs_b[key])
        actions = [rng.choice(np.flatnonzero(m)) for m in obs_a["action_mask"]]
        obs_a, r_a, te_a, tr_a, info_a = team.step(actions)
        obs_b, r_b, te_b, tr_b, info_b = generic.step(actions)
        assert (r_a, te_a, tr_a, info_a) == (r_b, te_b, tr_b, info_b)
        if te_a or tr_a:
            (obs_a, _), (obs_b, _) = team.reset(), generic.reset()


# -- mask conventions and absent agents ---------------------------------------------------------
@pytest.mark.parametrize("masks", ["obs", "info", "method"])
def test_mask_conventions(masks):
    task = MethodMaskEnv() if masks == "method" else TinyEnv(masks=masks)
    env = TeamEnv(task, layout=tiny_layout(own=2))
    obs, _ = env.reset()
    np.testing.assert_array_equal(obs["action_mask"], [[1, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(obs["obs"], [[1, 1, 1], [2, 2, 2]])


def test_no_masks_means_everything_available():
    env = TeamEnv(TinyEnv(), layout=tiny_layout(own=2))
    obs, _ = env.reset()
    assert obs["action_mask"].all()
    env.step([2, 2])
    assert env.parallel_env.last_actions == {"agent_0": 2, "agent_1": 2}


def test_vanished_agent_with_masks_gets_zero_obs_and_noop_only():
    env = TeamEnv(TinyEnv(masks="info", vanish_at=2), layout=tiny_layout(own=2))
    env.reset()
    env.step([1, 1])
    obs, _, terminated, truncated, _ = env.step([1, 1])  # agent_1 terminates here (its last obs is kept)
    assert not (terminated or truncated)
    obs, *_ = env.step([1, 0])
    assert np.all(obs["obs"][1] == 0)
    np.testing.assert_array_equal(obs["action_mask"][1], [1, 0, 0])
    assert env.parallel_env.last_actions == {"agent_0": 1}
    expected = r"action 1 of agent 'agent_1' is outside its action mask: available actions are \[0\]"
    with pytest.raises(TaskContractError, match=expected):
        env.step([1, 1])


def test_truncation_comes_from_the_env_limit():
    env = TeamEnv(TinyEnv(limit=3), layout=tiny_layout(own=2))
    env.reset()
    results = [env.step([0, 0])[2:4] for _ in range(3)]
    assert results == [(False, False), (False, False), (False, True)]


def test_explicit_episode_limit_truncates():
    env = TeamEnv(TinyEnv(limit=50), layout=tiny_layout(own=2), episode_limit=2)
    env.reset()
    assert env.step([0, 0])[2:4] == (False, False)
    _, _, terminated, truncated, info = env.step([0, 0])
    assert (terminated, truncated, info["is_success"]) == (False, True, False)


def test_flat_fallback_warns():
    with pytest.warns(UserWarning, match="cannot transfer across team sizes"):
        env = TeamEnv(TinyEnv(obs_width=5))
    assert env.layout.own_width == 5 and env.layout.obs_groups == () and env.layout.state_global == 4
    assert env.layout.agent_state_group is None


# -- contract errors ----------------------------------------------------------------------------
def test_error_different_rewards():
    env = TeamEnv(TinyEnv(unequal_rewards=True), layout=tiny_layout(own=2))
    env.reset()
    with pytest.raises(TaskContractError, match=r"agents received different rewards \{'agent_0': 2.0, 'agent_1': 1.0\}"):
        env.step([0, 0])


@pytest.mark.parametrize("reward", [np.array([1.0]), np.array([[1]], dtype=np.int32), np.array(1.0), np.float32(1.0), 1, True])
def test_a_reward_of_one_number_is_that_number(reward):
    env = TeamEnv(RewardEnv(reward), layout=tiny_layout(own=2))
    env.reset()
    _, team_reward, *_ = env.step([0, 0])
    assert type(team_reward) is float and team_reward == 1.0


@pytest.mark.parametrize(
    ("reward", "found"),
    [
        (np.array([1.0, 1.0]), r"an array of shape \(2,\) and dtype float64"),
        (np.array([]), r"an array of shape \(0,\) and dtype float64"),
        ("1.0", r"the string '1.0'"),
        (None, "None"),
        ([1.0], "a list"),
        (np.array(["1.0"]), r"an array of shape \(1,\) and dtype <U3"),
    ],
)
def test_error_reward_is_not_a_number(reward, found):
    env = TeamEnv(RewardEnv(reward), layout=tiny_layout(own=2))
    env.reset()
    env.parallel_env.reward = 1.0
    env.step([0, 0])
    env.parallel_env.reward = reward
    expected = rf"task 'tiny': the reward of agent 'agent_1' at step 2 is {found}: expected a real number"
    with pytest.raises(TaskContractError, match=expected):
        env.step([0, 0])


def test_error_observation_reshaped_mid_episode():
    """Documented in docs/guide/custom_env.md: an observation keeps its shape, or its flattened values would move."""
    env = TeamEnv(ReshapingEnv(at=2), layout=tiny_layout(own=5))
    obs, _ = env.reset()
    env.step([0, 0])
    expected = r"task 'tiny': observation of agent 'agent_1' has shape \(2, 3\) at step 2, but shape \(6,\) when"
    with pytest.raises(TaskContractError, match=expected):
        env.step([0, 0])


def test_error_missing_state():
    with pytest.raises(TaskContractError, match=r"NoStateEnv does not implement state\(\)"):
        TeamEnv(NoStateEnv(), layout=tiny_layout(own=2))


def test_error_agent_vanishes_without_masks():
    env = TeamEnv(TinyEnv(vanish_at=2), layout=tiny_layout(own=2))
    env.reset()
    env.step([0, 0])
    with pytest.raises(TaskContractError, match=r"agents \['agent_1'\] are missing at step 2 .* no action masks"):
        env.step([0, 0])


def test_error_observation_width_differs_from_layout():
    with pytest.raises(TaskContractError, match="observation width of the env is 3 but the entity layout declares 4"):
        TeamEnv(TinyEnv(obs_width=3), layout=tiny_layout(own=3))


def test_error_state_width_differs_from_layout():
    layout = EntityLayout(2, 2, (EntityGroup("ally", 1, 1),), (EntityGroup("agent", 2, 3),), 3)
    with pytest.raises(TaskContractError, match="state width of the env is 4 but the entity layout declares 6"):
        TeamEnv(TinyEnv(), layout=layout)


def test_error_observation_width_at_runtime():
    env = TeamEnv(TinyEnv(wrong_obs_width=7), layout=tiny_layout(own=2))
    with pytest.raises(TaskContractError, match="observation of agent 'agent_0' has width 7 but the entity layout declares 3"):
        env.reset()


def test_error_action_outside_mask():
    env = TeamEnv(TinyEnv(masks="obs"), layout=tiny_layout(own=2))
    env.reset()
    expected = r"action 2 of agent 'agent_1' is outside its action mask: available actions are \[0, 1\]"
    with pytest.raises(TaskContractError, match=expected):
        env.step([0, 2])


def test_error_action_off_the_grid():
    env = gym.make("mattar/Spread-2-v0")
    env.reset(options={"agents": [[0, 0], [3, 3]], "landmarks": [[5, 5], [5, 0]]})
    expected = r"action 1 of agent 'agent_0' is outside its action mask: available actions are \[0, 2, 4\]"
    with pytest.raises(TaskContractError, match=expected):
        env.step([1, 0])
    noop_env = gym.make("mattar/Spread-2-v0", invalid_action="noop")
    noop_env.reset(options={"agents": [[0, 0], [3, 3]], "landmarks": [[5, 5], [5, 0]]})
    noop_env.step([1, 0])
    np.testing.assert_array_equal(noop_env.parallel_env.core.pos[0], [[0, 0], [3, 3]])


def test_error_bad_action_shape():
    env = gym.make("mattar/Spread-2-v0")
    env.reset(seed=0)
    with pytest.raises(TaskContractError, match=r"expected 2 integer actions"):
        env.step([0, 0, 0])


def test_error_not_a_parallel_env():
    with pytest.raises(TypeError, match="TeamEnv needs a PettingZoo ParallelEnv"):
        TeamEnv(gym.make("CartPole-v1"))


def test_error_missing_episode_limit():
    env = TinyEnv()
    del env.episode_limit
    with pytest.raises(TaskContractError, match="cannot find the episode length"):
        TeamEnv(env, layout=tiny_layout(own=2))


def test_raw_pettingzoo_env_runs_with_the_flat_fallback():
    from sb3_mattar.envs.mpe import _import_simple_spread

    simple_spread = _import_simple_spread()
    raw = simple_spread.parallel_env(N=3, continuous_actions=False, local_ratio=0.0, max_cycles=4)
    with pytest.warns(UserWarning, match="declares no entity layout"):
        env = TeamEnv(raw)
    assert (env.episode_limit, env.task_id, env.layout.obs_dim) == (4, simple_spread.__name__.split(".")[-1], 18)
    obs, _ = env.reset(seed=0)
    assert obs in env.observation_space
    ends = [env.step([0, 1, 2])[2:4] for _ in range(4)]
    assert ends == [(False, False)] * 3 + [(False, True)]
