"""A PettingZoo env as a user would write one: not one of ours, no gymnasium id, built in the tests."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_mattar.common.layout import EntityGroup, EntityLayout


def rendezvous_layout(n_agents: int) -> EntityLayout:
    """Own token (position, 1), one ally token (relative position, 1) per other agent; the state holds positions."""
    return EntityLayout(
        n_agents=n_agents,
        own_width=2,
        obs_groups=(EntityGroup("ally", n_agents - 1, 2),),
        state_groups=(EntityGroup("agent", n_agents, 1),),
        n_basic_actions=3,
    )


class Rendezvous(ParallelEnv):
    """Agents on a line of ``size`` cells must meet on one cell. Actions: 0 stay, 1 left, 2 right (masked at the ends).

    Team reward: minus the spread of the positions over the line's length, plus 1 when they meet (which ends the
    episode); truncated after ``episode_limit`` steps.
    """

    metadata = {"name": "rendezvous", "render_modes": []}

    def __init__(self, n_agents: int = 2, size: int = 6, episode_limit: int = 12, with_layout: bool = True) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.n, self.size, self.episode_limit = n_agents, size, episode_limit
        if with_layout:
            self.layout = rendezvous_layout(n_agents)
        self._obs_space = spaces.Dict(
            {
                "observation": spaces.Box(-1, 1, (2 * n_agents,), np.float32),
                "action_mask": spaces.MultiBinary(3),
            }
        )
        self.state_space = spaces.Box(0, 1, (n_agents,), np.float32)
        self.rng = np.random.default_rng()
        self.pos = np.zeros(n_agents, dtype=int)
        self.t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(3)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.pos = self.rng.integers(0, self.size, self.n)
        self.t = 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        move = np.array([0, -1, 1])[[int(actions[a]) for a in self.possible_agents]]
        self.pos = np.clip(self.pos + move, 0, self.size - 1)
        self.t += 1
        met = bool(np.all(self.pos == self.pos[0]))
        reward = float(met) - (self.pos.max() - self.pos.min()) / self.size
        truncated = self.t >= self.episode_limit and not met
        obs = self._obs()
        rewards = dict.fromkeys(self.agents, reward)
        terms = dict.fromkeys(self.agents, met)
        truncs = dict.fromkeys(self.agents, truncated)
        infos = {a: {"is_success": met} for a in self.agents}
        if met or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        return (self.pos / self.size).astype(np.float32)

    def _obs(self) -> dict[str, Any]:
        out = {}
        for i, agent in enumerate(self.possible_agents):
            others = [j for j in range(self.n) if j != i]
            tokens = [self.pos[i] / self.size, 1.0]
            for j in others:
                tokens += [(self.pos[j] - self.pos[i]) / self.size, 1.0]
            mask = np.array([1, self.pos[i] > 0, self.pos[i] < self.size - 1], dtype=np.int8)
            out[agent] = {"observation": np.array(tokens, np.float32), "action_mask": mask}
        return out


class Uncopyable(Rendezvous):
    """A Rendezvous env that cannot be copied (as one holding a simulator process would be)."""

    def __deepcopy__(self, memo: dict) -> Uncopyable:
        raise TypeError("this env holds a simulator handle")
