"""A small sparse-reward PettingZoo task the library has never seen: two agents must meet on a goal cell.

Flat observations (no entity layout: ``TeamEnv`` uses its flat fallback), reward 1 only on the step
both agents stand on the goal, 30-step limit. Random play succeeds in a few percent of episodes.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])


class Rendezvous(ParallelEnv):
    """Two agents on a ``size`` x ``size`` grid; success when both are on the goal cell (a corner).

    Observation of an agent: its own position and the other agent's, scaled to [0, 1], plus a
    constant 1 (4 + 1 numbers). State: both positions. Actions: stay, N, S, W, E (moves off the grid
    stay in place).
    """

    metadata = {"name": "rendezvous_v0", "render_modes": []}

    def __init__(self, size: int = 4, max_steps: int = 30, goal: tuple[int, int] = (0, 0)) -> None:
        self.size, self.max_steps, self.goal = size, max_steps, np.array(goal)
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self.render_mode = None
        self._rng = np.random.default_rng()

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo recommends
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(0.0, 1.0, (5,), np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(5)

    @property
    def state_space(self) -> spaces.Box:
        return spaces.Box(0.0, 1.0, (4,), np.float32)

    def state(self) -> np.ndarray:
        return (self.pos.reshape(-1) / (self.size - 1)).astype(np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        scaled = self.pos / (self.size - 1)
        return {
            a: np.concatenate([scaled[i], scaled[1 - i], [1.0]]).astype(np.float32) for i, a in enumerate(self.possible_agents)
        }

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        # start anywhere but on the goal
        cells = [c for c in range(self.size * self.size) if c != self.goal[0] * self.size + self.goal[1]]
        self.pos = np.array(divmod(self._rng.choice(cells, 2), self.size)).T.astype(np.int64)
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        for i, a in enumerate(self.possible_agents):
            self.pos[i] = np.clip(self.pos[i] + MOVES[int(actions[a])], 0, self.size - 1)
        self.t += 1
        success = bool((self.pos == self.goal).all())
        truncated = self.t >= self.max_steps and not success
        reward = 1.0 if success else 0.0
        obs = self._obs()
        infos = {a: {"is_success": success} if (success or truncated) else {} for a in self.agents}
        rewards = dict.fromkeys(self.agents, reward)
        terms = dict.fromkeys(self.agents, success)
        truncs = dict.fromkeys(self.agents, truncated)
        if success or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos
