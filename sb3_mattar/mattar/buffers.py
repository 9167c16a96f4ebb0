"""Episode buffers for multi-agent value decomposition (docs/design.md, data flow).

One :class:`EpisodeBuffer` per task: an episode-major ring buffer, preallocated once from the
task's entity layout and episode limit. Rollouts write whole steps of ``n_envs`` parallel episodes
into a small per-env staging area; a finished episode is copied into the ring in one slice
assignment. Nothing is allocated per step.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch as th

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.team_env import TaskContractError
from sb3_mattar.common.validation import all_finite, episode_error, first_bad


class EpisodeBatch(NamedTuple):
    """A batch of episodes cut to the longest filled length ``T`` (torch tensors, CPU).

    Shapes: ``obs [B, T+1, n, obs_dim]``, ``state [B, T+1, S]``, ``avail [B, T+1, n, A]`` (bool),
    ``actions [B, T, n]`` (int64), ``reward [B, T]``, ``terminated [B, T]`` and ``filled [B, T]``
    (float 0/1).
    """

    obs: th.Tensor
    state: th.Tensor
    avail: th.Tensor
    actions: th.Tensor
    reward: th.Tensor
    terminated: th.Tensor
    filled: th.Tensor


def _action_dtype(n_actions: int) -> type[np.integer]:
    return np.uint8 if n_actions <= np.iinfo(np.uint8).max else np.int16


class EpisodeBuffer:
    """Episode-major ring buffer of one task.

    Storage (``E = buffer_size`` episodes, ``T = episode_limit``): ``obs [E, T+1, n, obs_dim]``
    and ``state [E, T+1, S]`` as ``obs_dtype`` (float32 by default; float16 halves the memory),
    ``avail [E, T+1, n, A]`` bool, ``actions [E, T, n]`` uint8 (int16 beyond 255 actions),
    ``reward [E, T]`` float32, ``terminated`` and ``filled [E, T]`` bool. Index ``T_ep`` of the
    ``T+1`` axis holds the observation after the last step (the ``terminal_observation`` of an
    auto-resetting VecEnv), so a truncated episode can bootstrap from it.

    :param layout: entity layout of the task (sizes of the arrays).
    :param episode_limit: maximum episode length T.
    :param buffer_size: number of episodes kept (oldest overwritten first).
    :param n_envs: number of parallel environments writing into the buffer.
    :param obs_dtype: storage dtype of observations and states.
    :param task_id: the task's name in error messages.

    A finished episode is checked before it is stored (:meth:`finish`): observations, states
    and rewards must be finite (with ``float16`` storage, values beyond its range of 65504 become
    infinite and are caught too) and every agent must have an available action at every step.
    """

    def __init__(
        self,
        layout: EntityLayout,
        episode_limit: int,
        buffer_size: int = 5000,
        n_envs: int = 1,
        obs_dtype: type[np.floating] | np.dtype = np.float32,
        task_id: str = "task",
    ) -> None:
        if episode_limit < 1:
            raise ValueError(f"episode_limit must be >= 1, got {episode_limit}")
        if buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1, got {buffer_size}")
        self.layout = layout
        self.episode_limit = int(episode_limit)
        self.buffer_size = int(buffer_size)
        self.n_envs = int(n_envs)
        self.obs_dtype = np.dtype(obs_dtype)
        self.task_id = task_id
        self.pos = 0
        self.full = False
        self.data = self._allocate(self.buffer_size)
        # staging area: one running episode per env, copied into ``data`` when it ends
        self.staging = self._allocate(self.n_envs)
        self.step_in_episode = np.zeros(self.n_envs, dtype=np.int64)

    # -- memory ------------------------------------------------------------------------------------
    def _shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        lay, t = self.layout, self.episode_limit
        n, a = lay.n_agents, lay.n_actions
        return {
            "obs": ((t + 1, n, lay.obs_dim), self.obs_dtype),
            "state": ((t + 1, lay.state_dim), self.obs_dtype),
            "avail": ((t + 1, n, a), np.dtype(bool)),
            "actions": ((t, n), np.dtype(_action_dtype(a))),
            "reward": ((t,), np.dtype(np.float32)),
            "terminated": ((t,), np.dtype(bool)),
            "filled": ((t,), np.dtype(bool)),
        }

    def _allocate(self, n_episodes: int) -> dict[str, np.ndarray]:
        return {k: np.zeros((n_episodes, *shape), dtype=dtype) for k, (shape, dtype) in self._shapes().items()}

    @property
    def bytes_per_episode(self) -> int:
        """Bytes one stored episode takes (all arrays)."""
        return self.episode_bytes(self.layout, self.episode_limit, self.obs_dtype)

    @property
    def nbytes(self) -> int:
        """Bytes of the whole ring (the staging area is ``n_envs`` episodes more)."""
        return sum(arr.nbytes for arr in self.data.values())

    @staticmethod
    def episode_bytes(layout: EntityLayout, episode_limit: int, obs_dtype: type[np.floating] | np.dtype = np.float32) -> int:
        """Bytes per episode of a task, without allocating a buffer."""
        item = np.dtype(obs_dtype).itemsize
        n, a, t = layout.n_agents, layout.n_actions, episode_limit
        return (
            (t + 1) * (n * layout.obs_dim + layout.state_dim) * item
            + (t + 1) * n * a  # avail, bool
            + t * n * np.dtype(_action_dtype(a)).itemsize
            + t * (4 + 1 + 1)  # reward float32, terminated, filled
        )

    # -- writing -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.buffer_size if self.full else self.pos

    def start(self, obs: np.ndarray, state: np.ndarray, avail: np.ndarray, env_indices: np.ndarray | None = None) -> None:
        """Write the first observation of new episodes in ``env_indices`` (all envs by default)."""
        idx = np.arange(self.n_envs) if env_indices is None else np.asarray(env_indices)
        s = self.staging
        for key in ("reward", "terminated", "filled"):
            s[key][idx] = 0
        s["obs"][idx, 0] = obs[idx]
        s["state"][idx, 0] = state[idx]
        s["avail"][idx, 0] = avail[idx]
        self.step_in_episode[idx] = 0

    def add_step(
        self,
        actions: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        next_obs: np.ndarray,
        next_state: np.ndarray,
        next_avail: np.ndarray,
    ) -> None:
        """Record one step of every env: the action taken and what followed it.

        ``next_*`` are the observations after the step (for a finished episode: its terminal
        observation, not the reset one).
        """
        env, t = np.arange(self.n_envs), self.step_in_episode
        if np.any(t >= self.episode_limit):
            raise RuntimeError(
                f"an episode ran longer than the task's episode_limit={self.episode_limit}; "
                "the env must truncate at its episode limit"
            )
        s = self.staging
        s["actions"][env, t] = actions
        s["reward"][env, t] = reward
        s["terminated"][env, t] = terminated
        s["filled"][env, t] = True
        s["obs"][env, t + 1] = next_obs
        s["state"][env, t + 1] = next_state
        s["avail"][env, t + 1] = next_avail
        self.step_in_episode += 1

    def finish(self, env_indices: np.ndarray) -> None:
        """Copy the finished episodes of ``env_indices`` into the ring.

        :raise NonFiniteError: if an episode holds NaN / infinite values; TaskContractError: if an agent
            has no available action at some step. Nothing is stored then.
        """
        env_indices = np.asarray(env_indices).reshape(-1)
        for i in env_indices:
            self._check_episode(int(i))
        for i in env_indices:
            for key, arr in self.data.items():
                arr[self.pos] = self.staging[key][i]
            self.pos = (self.pos + 1) % self.buffer_size
            self.full = self.full or self.pos == 0

    def _check_episode(self, i: int) -> None:
        s, n_steps = self.staging, int(self.step_in_episode[i])
        obs, state, reward = s["obs"][i, : n_steps + 1], s["state"][i, : n_steps + 1], s["reward"][i, :n_steps]
        avail = s["avail"][i, : n_steps + 1]
        if all_finite(obs) and all_finite(state) and all_finite(reward) and avail.any(-1).all():
            return
        for field, arr in (("obs", obs), ("state", state), ("reward", reward)):
            if not all_finite(arr):
                index, value = first_bad(arr)
                agent = str(index[1]) if field == "obs" else None
                # obs[t] is what step t returned (obs[0]: the reset), reward[t] the reward of step t + 1
                step = index[0] + 1 if field == "reward" else index[0]
                raise episode_error(self.task_id, field, step, agent, value, n_steps, i)
        step, agent = (int(v) for v in np.argwhere(~avail.any(-1))[0])
        when = "at reset" if step == 0 else f"after step {step}"
        raise TaskContractError(
            f"task {self.task_id!r}: agent {agent} has no available action {when} in an episode of {n_steps} "
            f"steps (env copy {i}); every agent needs at least one (an absent agent gets the no-op only). The episode "
            "was not stored"
        )

    # -- sampling ----------------------------------------------------------------------------------
    def can_sample(self, batch_size: int) -> bool:
        return len(self) >= batch_size

    def sample(self, batch_size: int, rng: np.random.Generator) -> EpisodeBatch:
        """Uniformly sample ``batch_size`` distinct episodes, cut to the longest filled length."""
        if not self.can_sample(batch_size):
            raise ValueError(f"cannot sample {batch_size} episodes from a buffer holding {len(self)}")
        idx = rng.choice(len(self), size=batch_size, replace=False)
        return self.get(idx)

    def get(self, idx: np.ndarray) -> EpisodeBatch:
        """The episodes at ring indices ``idx`` as an :class:`EpisodeBatch`."""
        d = self.data
        filled = d["filled"][idx]
        t_max = max(int(filled.sum(axis=1).max()), 1)

        def cut(key: str, length: int, dtype: th.dtype) -> th.Tensor:
            return th.from_numpy(np.ascontiguousarray(d[key][idx, :length])).to(dtype)

        return EpisodeBatch(
            obs=cut("obs", t_max + 1, th.float32),
            state=cut("state", t_max + 1, th.float32),
            avail=cut("avail", t_max + 1, th.bool),
            actions=cut("actions", t_max, th.int64),
            reward=cut("reward", t_max, th.float32),
            terminated=cut("terminated", t_max, th.float32),
            filled=th.from_numpy(filled[:, :t_max]).to(th.float32),
        )


def concat_batches(batches: list[EpisodeBatch]) -> EpisodeBatch:
    """Stack batches of tasks with one layout along the batch axis, zero-padding time to the longest.

    Padding is unfilled (``filled = 0``), so it adds nothing to a masked loss.
    """
    if len(batches) == 1:
        return batches[0]
    t_max = max(b.filled.shape[1] for b in batches)

    def pad(x: th.Tensor, length: int) -> th.Tensor:
        if x.shape[1] == length:
            return x
        return th.cat([x, x.new_zeros((x.shape[0], length - x.shape[1], *x.shape[2:]))], dim=1)

    lengths = {"obs": t_max + 1, "state": t_max + 1, "avail": t_max + 1}
    return EpisodeBatch(*(th.cat([pad(getattr(b, f), lengths.get(f, t_max)) for b in batches]) for f in EpisodeBatch._fields))


def physical_memory_bytes() -> int | None:
    """This machine's RAM in bytes, or None where the OS does not say (``os.sysconf``)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def _size(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.1f} GiB" if n_bytes >= 2**30 else f"{n_bytes / 2**20:.1f} MiB"


def warn_if_buffers_exceed_memory(buffers: Sequence[EpisodeBuffer], fraction: float = 0.5) -> None:
    """Warn when the rings, once full, would take more than ``fraction`` of this machine's RAM.

    The rings are allocated at once but their pages are touched only as episodes arrive, so an oversized
    ``buffer_size`` does not fail at the start: the run is killed for memory hours later (SMAX's 10m_vs_11m
    takes 1.4 MB per episode, 6.9 GB for the default 5000).
    """
    ram = physical_memory_bytes()
    total = sum(buffer.nbytes for buffer in buffers)
    if not buffers or ram is None or total <= fraction * ram:
        return
    largest = max(buffers, key=lambda buffer: buffer.nbytes)
    warnings.warn(
        f"the episode buffers of {len(buffers)} task(s) take {_size(total)} once full, more than "
        f"{fraction:.0%} of this machine's {_size(ram)} (buffer_size={largest.buffer_size} episodes per task; "
        f"{largest.task_id!r}: {largest.bytes_per_episode / 2**20:.2f} MiB per episode). Memory fills as episodes "
        "arrive, so the run may be killed for memory long after it starts: pass a smaller buffer_size, or "
        "obs_dtype='float16' to halve the observations",
        stacklevel=3,
    )
