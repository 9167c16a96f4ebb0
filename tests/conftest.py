"""Shared test fixtures: a tiny TeamEnv-like mock task with an entity layout (and optional targets)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mattar.common.layout import EntityGroup, EntityLayout
from sb3_mattar.common.utils import torch_threads

MOVES = np.array([[0, 0], [0, 1], [0, -1], [1, 0], [-1, 0]])


class MockTeamEnv(gym.Env):
    """n agents and n landmarks on a ``size`` x ``size`` grid; success when every landmark is covered.

    With ``n_enemies > 0`` the observation has an ``enemy`` target group: action ``5 + j`` attacks
    enemy j (available when it is alive and at most one cell away), each kill pays 1.

    :param n_agents: agents (and landmarks).
    :param size: grid side (default: 3, or larger when the entities need room).
    :param episode_limit: time limit (truncation).
    :param n_enemies: enemies (action targets).
    :param task_id: the task's id.
    """

    def __init__(
        self,
        n_agents: int = 2,
        size: int | None = None,
        episode_limit: int = 10,
        n_enemies: int = 0,
        task_id: str | None = None,
    ):
        size = size or max(3, int(np.ceil(np.sqrt(2 * n_agents + n_enemies))) + 1)
        self.n_agents, self.size, self.episode_limit, self.n_enemies = n_agents, size, episode_limit, n_enemies
        self.task_id = task_id or f"mock/Spread-{n_agents}-{n_enemies}"
        obs_groups = [EntityGroup("ally", n_agents - 1, 2), EntityGroup("landmark", n_agents, 2)]
        state_groups = [EntityGroup("agent", n_agents, 2), EntityGroup("landmark", n_agents, 2)]
        if n_enemies:
            obs_groups.append(EntityGroup("enemy", n_enemies, 3))
            state_groups.append(EntityGroup("enemy", n_enemies, 3))
        self.layout = EntityLayout(
            n_agents=n_agents,
            own_width=2,
            obs_groups=tuple(obs_groups),
            state_groups=tuple(state_groups),
            n_basic_actions=5,
            target_group="enemy" if n_enemies else None,
        )
        self.n_actions = self.layout.n_actions
        self.observation_space = spaces.Dict(
            obs=spaces.Box(-1.0, 1.0, (n_agents, self.layout.obs_dim), np.float32),
            state=spaces.Box(-1.0, 1.0, (self.layout.state_dim,), np.float32),
            action_mask=spaces.MultiBinary((n_agents, self.n_actions)),
        )
        self.action_space = spaces.MultiDiscrete([self.n_actions] * n_agents)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        cells = self.np_random.choice(self.size * self.size, size=2 * self.n_agents + self.n_enemies, replace=False)
        pos = np.stack([cells // self.size, cells % self.size], axis=-1)
        self.agents = pos[: self.n_agents]
        self.landmarks = pos[self.n_agents : 2 * self.n_agents]
        self.enemies = pos[2 * self.n_agents :]
        self.alive = np.ones(self.n_enemies, dtype=bool)
        self.t = 0
        return self._obs(), {}

    def _obs(self) -> dict[str, np.ndarray]:
        s = float(self.size)
        obs = []
        for i in range(self.n_agents):
            others = np.delete(self.agents, i, axis=0) - self.agents[i]
            parts = [self.agents[i] / s, others.ravel() / s, (self.landmarks - self.agents[i]).ravel() / s]
            if self.n_enemies:
                rel = (self.enemies - self.agents[i]) / s
                parts.append((np.concatenate([rel, np.ones((self.n_enemies, 1))], 1) * self.alive[:, None]).ravel())
            obs.append(np.concatenate(parts))
        state = [self.agents.ravel() / s, self.landmarks.ravel() / s]
        if self.n_enemies:
            state.append((np.concatenate([self.enemies / s, np.ones((self.n_enemies, 1))], 1) * self.alive[:, None]).ravel())
        return {
            "obs": np.asarray(obs, dtype=np.float32),
            "state": np.concatenate(state).astype(np.float32),
            "action_mask": self._mask(),
        }

    def _mask(self) -> np.ndarray:
        mask = np.zeros((self.n_agents, self.n_actions), dtype=np.int8)
        mask[:, :5] = 1
        if self.n_enemies:
            dist = np.abs(self.agents[:, None] - self.enemies[None]).max(-1)
            mask[:, 5:] = (dist <= 1) & self.alive[None]
        return mask

    def step(self, actions):
        actions = np.asarray(actions)
        assert self._mask()[np.arange(self.n_agents), actions].all(), "unavailable action taken"
        reward = 0.0
        for i, a in enumerate(actions):
            if a < 5:
                self.agents[i] = np.clip(self.agents[i] + MOVES[a], 0, self.size - 1)
            elif self.alive[a - 5]:
                self.alive[a - 5] = False
                reward += 1.0
        covered = (np.abs(self.landmarks[:, None] - self.agents[None]).sum(-1) == 0).any(-1)
        reward += float(covered.mean()) - 1.0
        self.t += 1
        success = bool(covered.all() and not self.alive.any())
        truncated = self.t >= self.episode_limit and not success
        info = {"is_success": success} if (success or truncated) else {}
        return self._obs(), reward, success, truncated, info


def make_mock_vec_env(n_envs: int = 2, **kwargs: Any) -> DummyVecEnv:
    """``n_envs`` Monitor-wrapped copies of :class:`MockTeamEnv` as an SB3 VecEnv."""
    return DummyVecEnv([lambda: Monitor(MockTeamEnv(**kwargs)) for _ in range(n_envs)])


@pytest.fixture(autouse=True, scope="session")
def _single_thread():
    # the CI machine has 2 shared cores: one torch thread avoids oversubscription and keeps runs reproducible
    with torch_threads(1):
        yield
