"""Small stand-in team environments for the explainer tests (used where the shipped envs are not needed)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_mattar.common.layout import EntityGroup, EntityLayout

# the eight source goals of the stand-in case study: a ring around the start
RING = [(3, 0), (2, 2), (0, 3), (-2, 2), (-3, 0), (-2, -2), (0, -3), (2, -2)]
MOVES = np.array([(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)])


class MockNavigation(gym.Env):
    """Two agents start at the origin of a grid; the team reward is minus their mean distance to the goal.

    The goal is seen (in the observation and the state) only within ``sight`` cells of an agent,
    so the reward is what tells tasks apart.
    """

    def __init__(self, goal: tuple[int, int] = (3, 0), size: int = 4, sight: float = 1.5, max_steps: int = 20) -> None:
        self.goal, self.size, self.sight, self.max_steps = np.array(goal, float), size, sight, max_steps
        self.layout = EntityLayout(
            n_agents=2,
            own_width=2,
            obs_groups=(EntityGroup("ally", 1, 3), EntityGroup("goal", 1, 3)),
            state_groups=(EntityGroup("agent", 2, 2), EntityGroup("goal", 1, 3)),
            n_basic_actions=5,
        )
        lay = self.layout
        self.observation_space = spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (2, lay.obs_dim), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (lay.state_dim,), np.float32),
                "action_mask": spaces.MultiBinary((2, lay.n_actions)),
            }
        )
        self.action_space = spaces.MultiDiscrete([lay.n_actions] * 2)

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = np.zeros((2, 2))
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + MOVES[np.asarray(action)], -self.size, self.size)
        self.t += 1
        dist = np.linalg.norm(self.pos - self.goal, axis=1)
        reward = -float(dist.mean()) / self.size
        terminated = bool((dist < 0.5).all())
        truncated = self.t >= self.max_steps
        return self._obs(), reward, terminated, truncated, {}

    def _obs(self):
        s = self.size
        rel_goal = (self.goal - self.pos) / s
        seen = np.linalg.norm(self.goal - self.pos, axis=1) <= self.sight
        obs = np.zeros((2, self.layout.obs_dim), np.float32)
        obs[:, :2] = self.pos / s
        obs[:, 2:4] = (self.pos[::-1] - self.pos) / s
        obs[:, 4] = 1.0
        obs[:, 5:7] = rel_goal * seen[:, None]
        obs[:, 7] = seen
        state = np.zeros(self.layout.state_dim, np.float32)
        state[:4] = (self.pos / s).ravel()
        if seen.any():
            state[4:7] = (*(self.goal / s), 1.0)
        mask = np.ones((2, self.layout.n_actions), np.int8)
        return {"obs": obs, "state": state, "action_mask": mask}


class MockTargets(gym.Env):
    """A tiny task with a target group (action ``n_basic + k`` hits enemy k) and dead allies, for shape tests."""

    def __init__(self, n_agents: int = 3, n_enemies: int = 2) -> None:
        self.layout = EntityLayout(
            n_agents=n_agents,
            own_width=2,
            obs_groups=(EntityGroup("ally", n_agents - 1, 2), EntityGroup("enemy", n_enemies, 2)),
            state_groups=(EntityGroup("agent", n_agents, 2), EntityGroup("enemy", n_enemies, 2)),
            n_basic_actions=2,
            target_group="enemy",
            obs_global=1,
            state_global=1,
        )
        lay = self.layout
        self.observation_space = spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (n_agents, lay.obs_dim), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (lay.state_dim,), np.float32),
                "action_mask": spaces.MultiBinary((n_agents, lay.n_actions)),
            }
        )
        self.action_space = spaces.MultiDiscrete([lay.n_actions] * n_agents)

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.hp = np.ones(self.layout.n_agents + self.layout.n_targets)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        n = self.layout.n_agents
        action = np.asarray(action)
        hits = np.bincount(action[action >= 2] - 2, minlength=self.layout.n_targets)
        self.hp[n:] = np.maximum(self.hp[n:] - 0.25 * hits, 0)
        self.hp[:n] = np.maximum(self.hp[:n] - 0.3 * self.np_random.random(n), 0)
        self.t += 1
        return self._obs(), float(hits.sum()), bool(self.hp[n:].sum() == 0), self.t >= 8, {}

    def _obs(self):
        lay, n = self.layout, self.layout.n_agents
        tok = np.stack([self.hp, self.hp > 0], axis=1).astype(np.float32) * (self.hp > 0)[:, None]
        obs = np.zeros((n, lay.obs_dim), np.float32)
        for i in range(n):
            if self.hp[i] > 0:
                allies = np.delete(tok[:n], i, axis=0)
                obs[i] = np.concatenate([tok[i], allies.ravel(), tok[n:].ravel(), [self.t / 8]])
        state = np.concatenate([tok.ravel(), [self.t / 8]]).astype(np.float32)
        mask = np.ones((n, lay.n_actions), np.int8)
        mask[:, 2:] = self.hp[n:] > 0
        mask[self.hp[:n] <= 0, 1:] = 0
        return {"obs": obs, "state": state, "action_mask": mask}
