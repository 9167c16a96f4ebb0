"""Collecting episodes of one training task: its runner (VecEnv, buffer, GRU state) and one rollout.

A rollout steps the task's ``n_envs`` copies with the epsilon-greedy policy until ``n_envs``
episodes have ended, storing every step in the task's episode buffer; it returns SB3's
:class:`~stable_baselines3.common.type_aliases.RolloutReturn`.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import RolloutReturn
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.team_env import TaskContractError
from sb3_mattar.common.validation import check_mask, mask_values_ok
from sb3_mattar.common.vec_env import TeamVecEnv
from sb3_mattar.mattar.buffers import EpisodeBuffer
from sb3_mattar.mattar.task_registry import TaskInfo

if TYPE_CHECKING:
    from sb3_mattar.mattar.mattar import MATTAR


class TaskRunner:
    """Everything needed to collect episodes of one training task (not saved): VecEnv, buffer, GRU state."""

    def __init__(self, info: TaskInfo, vec_env: VecEnv, buffer: EpisodeBuffer, stats_window_size: int) -> None:
        self.info, self.vec_env, self.buffer = info, vec_env, buffer
        self.last_obs: dict[str, np.ndarray] | None = None
        self.hidden: th.Tensor | None = None
        self.ep_rewards: deque = deque(maxlen=stats_window_size)
        self.ep_successes: deque = deque(maxlen=stats_window_size)
        self.n_episodes = 0
        self.n_steps = 0  # env steps collected on this task (its own epsilon schedule)
        # our batched cores build masks from tables (TeamEnv checks those of other envs itself); others: every step
        self.check_masks = not isinstance(vec_env, TeamVecEnv)
        # the task as it was given (an id can be built again, e.g. for phase 1's validation data)
        self.source: Any = None

    def start_episodes(self, policy: Any, obs: dict[str, np.ndarray] | None = None) -> None:
        """Start new episodes in every copy (from ``obs`` when given, else a reset), with zero GRU states."""
        obs = self.vec_env.reset() if obs is None else obs
        self.last_obs = obs
        self.hidden = policy.agent_net.initial_state(self.vec_env.num_envs * self.info.layout.n_agents)
        self.buffer.start(obs["obs"], obs["state"], obs["action_mask"])


def collect_rollout(model: MATTAR, runner: TaskRunner, callback: BaseCallback) -> RolloutReturn:
    """Step one task's VecEnv until ``n_envs`` episodes end, storing the steps in its buffer.

    Counts ``model.num_timesteps`` per step (callbacks read it) and calls ``callback.on_step``
    after every vectorised step; ``continue_training`` is False when a callback stopped training.
    """
    vec_env, buffer, layout = runner.vec_env, runner.buffer, runner.info.layout
    n_envs, n_agents = vec_env.num_envs, layout.n_agents
    z = model._z_tensor(model.task_z(runner.info.task_id), n_envs)
    model.policy.set_training_mode(False)
    callback.on_rollout_start()
    finished, steps = 0, 0
    while finished < n_envs:
        obs = runner.last_obs
        model.exploration_rate = model._epsilon(runner)
        actions, runner.hidden = model.policy.act(
            *model.policy.obs_to_tensors(obs, model.device), layout, z, runner.hidden, model.exploration_rate, model._rng
        )
        new_obs, rewards, dones, infos = vec_env.step(actions)
        if runner.check_masks and not mask_values_ok(new_obs["action_mask"]):
            check_mask(new_obs["action_mask"], f"task {runner.info.task_id!r}: action_mask", exc=TaskContractError)
        model.num_timesteps += n_envs
        runner.n_steps += n_envs
        steps += 1
        done_idx = np.flatnonzero(dones)
        store_step(buffer, actions, rewards, new_obs, infos, done_idx)
        if done_idx.size:
            # a finished copy starts its next episode with a zero GRU state
            runner.hidden.view(1, n_envs, n_agents, -1)[:, done_idx] = 0.0
            finished += done_idx.size
            record_episodes(model, runner, infos, done_idx)
        model._update_info_buffer(infos, dones)
        runner.last_obs = new_obs
        model._last_obs = new_obs
        callback.update_locals(locals())
        if not callback.on_step():
            callback.on_rollout_end()
            return RolloutReturn(steps * n_envs, finished, continue_training=False)
    callback.on_rollout_end()
    return RolloutReturn(steps * n_envs, finished, continue_training=True)


def store_step(
    buffer: EpisodeBuffer,
    actions: np.ndarray,
    rewards: np.ndarray,
    new_obs: dict[str, np.ndarray],
    infos: list[dict[str, Any]],
    done_idx: np.ndarray,
) -> None:
    """Add one vectorised step to the buffer; finished copies close their episode and start the next one.

    Time limits are not terminal: a truncated episode stores its last observation (for the
    bootstrap), a terminated one marks ``terminated``.
    """
    next_obs = with_terminal_obs(new_obs, infos, done_idx)
    truncated = np.array([infos[i].get("TimeLimit.truncated", False) for i in done_idx], dtype=bool)
    terminated = np.zeros(len(infos), dtype=bool)
    terminated[done_idx] = ~truncated
    buffer.add_step(actions, rewards, terminated, next_obs["obs"], next_obs["state"], next_obs["action_mask"])
    if done_idx.size:
        buffer.finish(done_idx)
        buffer.start(new_obs["obs"], new_obs["state"], new_obs["action_mask"], done_idx)


def record_episodes(model: MATTAR, runner: TaskRunner, infos: list[dict[str, Any]], done_idx: np.ndarray) -> None:
    """Count the finished episodes and keep their return and success for the rollout statistics."""
    for i in done_idx:
        info = infos[i]
        runner.n_episodes += 1
        model._episode_num += 1
        if "episode" in info:
            runner.ep_rewards.append(info["episode"]["r"])
        if "is_success" in info:
            runner.ep_successes.append(float(info["is_success"]))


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


def log_rollouts(model: MATTAR, runners: dict[str, TaskRunner]) -> None:
    """Record the rollout statistics (overall and per task) and the time figures, then dump them."""
    logger = model.logger

    def record_mean(key: str, values: list[float]) -> None:
        if values:
            logger.record(key, safe_mean(values))

    elapsed = max((time.time_ns() - model.start_time) / 1e9, sys.float_info.epsilon)
    record_mean("rollout/ep_rew_mean", [r for runner in runners.values() for r in runner.ep_rewards])
    if model.ep_info_buffer:
        logger.record("rollout/ep_len_mean", safe_mean([ep["l"] for ep in model.ep_info_buffer]))
    record_mean("rollout/success_rate", [s for runner in runners.values() for s in runner.ep_successes])
    if len(runners) > 1:
        for task_id, runner in runners.items():
            short = task_id.split("/")[-1]
            record_mean(f"rollout/ep_rew_mean_{short}", list(runner.ep_rewards))
            record_mean(f"rollout/success_rate_{short}", list(runner.ep_successes))
    logger.record("time/episodes", model._episode_num, exclude="tensorboard")
    logger.record("train/epsilon", model.exploration_rate)
    logger.record("time/fps", int((model.num_timesteps - model._num_timesteps_at_start) / elapsed))
    logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
    logger.record("time/total_timesteps", model.num_timesteps, exclude="tensorboard")
    logger.dump(step=model.num_timesteps)
