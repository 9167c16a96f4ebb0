"""One training task's collection state (:class:`TaskRunner`: VecEnv, buffer, GRU state) and how a
vectorised step goes into its episode buffer. The rollout loop itself is the learner's
:meth:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition.collect_rollout`.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.vec_env import TeamVecEnv
from sb3_mattar.mattar.buffers import EpisodeBuffer
from sb3_mattar.mattar.task_registry import TaskInfo


class TaskRunner:
    """Everything needed to collect episodes of one training task (not saved): VecEnv, buffer, GRU state."""

    def __init__(self, info: TaskInfo, vec_env: VecEnv, buffer: EpisodeBuffer, stats_window_size: int) -> None:
        self.info, self.vec_env, self.buffer = info, vec_env, buffer
        self.last_obs: dict[str, np.ndarray] | None = None
        self.hidden: th.Tensor | None = None
        self.ep_rewards: deque = deque(maxlen=stats_window_size)
        self.ep_successes: deque = deque(maxlen=stats_window_size)
        self.n_episodes = 0
        self.n_steps = 0  # env steps collected on this task (its own epsilon schedule and budget)
        self.n_updates = 0  # gradient updates its batches took part in
        # our batched cores build masks from tables (TeamEnv checks those of other envs itself); others: every step
        self.check_masks = not isinstance(vec_env, TeamVecEnv)
        # the task as it was given (an id can be built again, e.g. for phase 1's validation data)
        self.source: Any = None

    def record_episodes(self, infos: list[dict[str, Any]], done_idx: np.ndarray) -> None:
        """Count the finished episodes and keep their return and success for the rollout statistics."""
        for i in done_idx:
            info = infos[i]
            self.n_episodes += 1
            if "episode" in info:
                self.ep_rewards.append(info["episode"]["r"])
            if "is_success" in info:
                self.ep_successes.append(float(info["is_success"]))

    def start_episodes(self, policy: Any, obs: dict[str, np.ndarray] | None = None) -> None:
        """Start new episodes in every copy (from ``obs`` when given, else a reset), with zero GRU states."""
        obs = self.vec_env.reset() if obs is None else obs
        self.last_obs = obs
        self.hidden = policy.agent_net.initial_state(self.vec_env.num_envs * self.info.layout.n_agents)
        self.buffer.start(obs["obs"], obs["state"], obs["action_mask"])


def store_step(
    buffer: EpisodeBuffer,
    actions: np.ndarray,
    rewards: np.ndarray,
    new_obs: dict[str, np.ndarray],
    infos: list[dict[str, Any]],
    done_idx: np.ndarray,
    timeout_as_terminal: bool = False,
) -> None:
    """Add one vectorised step to the buffer; finished copies close their episode and start the next one.

    Time limits are not terminal: a truncated episode stores its last observation (for the
    bootstrap), a terminated one marks ``terminated``; ``timeout_as_terminal`` marks a truncation
    ``terminated`` too (no bootstrap, as the authors' runner stores it).
    """
    next_obs = with_terminal_obs(new_obs, infos, done_idx)
    truncated = np.array([infos[i].get("TimeLimit.truncated", False) for i in done_idx], dtype=bool)
    if timeout_as_terminal:
        truncated[:] = False
    terminated = np.zeros(len(infos), dtype=bool)
    terminated[done_idx] = ~truncated
    buffer.add_step(actions, rewards, terminated, next_obs["obs"], next_obs["state"], next_obs["action_mask"])
    if done_idx.size:
        buffer.finish(done_idx)
        buffer.start(new_obs["obs"], new_obs["state"], new_obs["action_mask"], done_idx)


def with_terminal_obs(
    new_obs: dict[str, np.ndarray], infos: list[dict[str, Any]], done_idx: np.ndarray
) -> dict[str, np.ndarray]:
    """``new_obs`` with the rows of finished envs replaced by their ``terminal_observation``."""
    if done_idx.size == 0:
        return new_obs
    out = {k: v.copy() for k, v in new_obs.items()}
    for i in done_idx:
        terminal = infos[i].get("terminal_observation")
        if terminal is not None:
            for key in out:
                out[key][i] = terminal[key]
    return out


def group_by_layout(runners: list[TaskRunner]) -> list[list[TaskRunner]]:
    """Runners grouped by entity layout, in order of first appearance (one network pass per group)."""
    groups: dict[EntityLayout, list[TaskRunner]] = {}
    for runner in runners:
        groups.setdefault(runner.info.layout, []).append(runner)
    return list(groups.values())
