"""A batched numpy simple_spread: mpe2's ``simple_spread`` physics for B copies at once.

(mpe2 1.0 and 1.1 call it ``simple_spread_v3``, 1.2 ``simple_spread_v4``; the physics is the same.)

:class:`MPESpreadCore` reproduces mpe2's maths (discrete actions, ``local_ratio=0``) on arrays
``pos [B, N, 2]``, ``vel [B, N, 2]`` and ``landmarks [B, N, 2]``, so a vector step is a handful
of numpy calls and mpe2 is not needed. Per step, as mpe2's ``World.step``:

1. action force: action 0 no-op, 1 ``-x``, 2 ``+x``, 3 ``-y``, 4 ``+y``, times the sensitivity 5;
2. contact force of every pair of agents (landmarks do not collide): ``contact_force * delta / dist
   * penetration`` with ``penetration = logaddexp(0, -(dist - 2 * size) / margin) * margin``;
3. ``pos += vel * dt``, then ``vel = vel * (1 - damping) + force / mass * dt`` (mass 1, no max speed).

Copy i reset with seed s draws, like mpe2 ``reset(seed=s)``, each agent's position and then each
landmark's position from ``uniform(-1, 1)`` of ``np.random.default_rng(s)`` (gymnasium's
``np_random(s)`` is that generator); velocities start at zero. Observations, state, reward and
success are those of :class:`~sb3_mattar.envs.mpe.MPESpreadEnv` (module docstring of
:mod:`sb3_mattar.envs.mpe`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore
from sb3_mattar.envs.mpe import mpe_spread_layout

N_ACTIONS = 5
# unit force of each discrete action, in mpe2's order: no-op, -x, +x, -y, +y
ACTION_DIRECTIONS = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


class MPESpreadCore(BatchedTaskCore):
    """B copies of mpe2 ``simple_spread`` (N agents, N landmarks) in numpy.

    Floating-point operations follow mpe2's order (float64 throughout, observations cast to
    float32 at the end), so trajectories match mpe2's step for step up to rounding in the last
    bits of sums.

    :param n_agents: number of agents and landmarks N.
    :param max_cycles: steps per episode (the episode is truncated there).
    :param success_radius: distance at which a landmark counts as covered for success.
    :param n_envs: number of copies B.
    :param task_id: name of the task.
    """

    # mpe2 World and simple_spread constants
    dt: ClassVar[float] = 0.1
    damping: ClassVar[float] = 0.25
    contact_force: ClassVar[float] = 1e2
    contact_margin: ClassVar[float] = 1e-3
    agent_size: ClassVar[float] = 0.15
    sensitivity: ClassVar[float] = 5.0
    mass: ClassVar[float] = 1.0
    state_arrays: ClassVar[tuple[str, ...] | None] = ("pos", "vel", "landmarks")

    def __init__(
        self,
        n_agents: int = 3,
        max_cycles: int = 25,
        success_radius: float = 0.1,
        n_envs: int = 1,
        task_id: str | None = None,
    ) -> None:
        super().__init__(n_envs=n_envs, task_id=task_id)
        if n_agents < 2:
            raise ValueError(f"simple_spread needs n_agents >= 2, got {n_agents}")
        self.n_agents = int(n_agents)
        self.n_actions = N_ACTIONS
        self.episode_limit = int(max_cycles)
        self.success_radius = float(success_radius)
        self.layout = mpe_spread_layout(self.n_agents)
        n, b = self.n_agents, self.n_envs
        # _others[i] = the other agents in index order (mpe2's observation and force order)
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)
        self._action_force = ACTION_DIRECTIONS * self.sensitivity
        self.pos = np.zeros((b, n, 2))
        self.vel = np.zeros((b, n, 2))
        self.landmarks = np.zeros((b, n, 2))
        self._mask = np.ones((b, n, N_ACTIONS), dtype=np.int8)

    def config(self) -> dict[str, Any]:
        return {"n_agents": self.n_agents, "max_cycles": self.episode_limit, "success_radius": self.success_radius}

    # -- reset ----------------------------------------------------------------------------------
    def _reset_one(self, i: int, rng: np.random.Generator, options: dict[str, Any]) -> None:
        # mpe2 draws uniform(-1, 1, 2) per agent, then per landmark: the same stream as one (N, 2) draw each
        self.pos[i] = rng.uniform(-1, 1, (self.n_agents, 2))
        self.landmarks[i] = rng.uniform(-1, 1, (self.n_agents, 2))
        self.vel[i] = 0.0
        if "agents" in options or "landmarks" in options:
            self.set_positions(options.get("agents"), options.get("landmarks"), index=i)

    def set_positions(self, agents: Any = None, landmarks: Any = None, index: int = 0) -> None:
        """Place agents ``[N, 2]`` (at rest) and/or landmarks ``[N, 2]`` in copy ``index``.

        :param agents: ``(x, y)`` per agent, or None to keep them.
        :param landmarks: ``(x, y)`` per landmark, or None to keep them.
        :param index: the copy.
        """
        for name, value, target in (("agents", agents, self.pos), ("landmarks", landmarks, self.landmarks)):
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64)
            if value.shape != (self.n_agents, 2):
                raise ValueError(f"{name} must have shape {(self.n_agents, 2)} (x, y per entity), got {value.shape}")
            target[index] = value
        if agents is not None:
            self.vel[index] = 0.0

    # -- dynamics -------------------------------------------------------------------------------
    def _forces(self, actions: np.ndarray) -> np.ndarray:
        """Total force on every agent ``[B, N, 2]``: the action force, then the contacts in agent order."""
        delta = self.pos[:, :, None, :] - self.pos[:, self._others]  # [B, i, j, 2]: p_i - p_j for j != i
        dist = np.sqrt(np.square(delta).sum(-1))
        k = self.contact_margin
        penetration = np.logaddexp(0.0, -(dist - 2 * self.agent_size) / k) * k
        terms = np.empty((self.n_envs, self.n_agents, self.n_agents, 2))
        terms[:, :, 0] = self._action_force.take(actions, axis=0)
        terms[:, :, 1:] = self.contact_force * delta / dist[..., None] * penetration[..., None]
        # a cumulative sum adds term after term, in mpe2's order (u + f_0) + f_1 + ... (sum() may pair them up)
        return terms.cumsum(axis=2)[:, :, -1]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs, self.n_agents)
        force = self._forces(actions)
        self.pos += self.vel * self.dt
        self.vel *= 1 - self.damping
        self.vel += (force / self.mass) * self.dt
        self.t += 1
        nearest = self._landmark_dist().min(axis=2)  # [B, L]
        reward = -nearest.cumsum(axis=1)[:, -1]  # landmark after landmark, as mpe2 sums
        success = (nearest < self.success_radius).all(axis=1)
        truncated = self.t >= self.episode_limit
        return reward, np.zeros(self.n_envs, dtype=bool), truncated, success

    def _landmark_dist(self) -> np.ndarray:
        """Distance of every landmark to every agent, ``[B, L, N]``."""
        delta = self.pos[:, None, :, :] - self.landmarks[:, :, None, :]
        return np.sqrt(np.square(delta).sum(-1))

    def success(self) -> np.ndarray:
        """``[B]``: every landmark has an agent within ``success_radius`` now."""
        return (self._landmark_dist().min(axis=2) < self.success_radius).all(axis=1)

    # -- views ----------------------------------------------------------------------------------
    def obs(self) -> np.ndarray:
        pos = self.pos
        rel_landmarks = self.landmarks[:, None, :, :] - pos[:, :, None, :]  # [B, i, l, 2]
        rel_others = pos[:, self._others] - pos[:, :, None, :]  # [B, i, j, 2]
        b, n = self.n_envs, self.n_agents
        parts = (self.vel, pos, rel_landmarks.reshape(b, n, -1), rel_others.reshape(b, n, -1))
        return np.concatenate(parts, axis=-1).astype(np.float32)

    def state(self) -> np.ndarray:
        agents = np.concatenate([self.pos, self.vel], axis=-1).reshape(self.n_envs, -1)
        return np.concatenate([agents, self.landmarks.reshape(self.n_envs, -1)], axis=-1).astype(np.float32)

    def action_mask(self) -> np.ndarray:
        return self._mask.copy()


class BatchedMPESpreadEnv(BatchedParallelEnv):
    """PettingZoo ``ParallelEnv`` of simple_spread on :class:`MPESpreadCore` (no mpe2 needed).

    The default env of the ``mattar/MPESpread-<N>-v0`` ids; :class:`~sb3_mattar.envs.mpe.MPESpreadEnv`
    (``mattar/MPE2Spread-<N>-v0``) runs mpe2 itself. ``reset(options={"agents": [[x, y], ...],
    "landmarks": [[x, y], ...]})`` places entities (after the usual random draws).

    :param n_agents: number of agents and landmarks N.
    :param max_cycles: steps per episode (the episode is truncated there).
    :param success_radius: distance at which a landmark counts as covered for ``is_success``.
    :param task_id: name of the task.
    """

    metadata = {"name": "mattar_mpe_spread", "render_modes": [], "is_parallelizable": True}
    core_cls = MPESpreadCore

    def __init__(
        self,
        n_agents: int = 3,
        max_cycles: int = 25,
        success_radius: float = 0.1,
        task_id: str | None = None,
    ) -> None:
        super().__init__(
            task_id=task_id or f"mattar/MPESpread-{n_agents}-v0",
            n_agents=n_agents,
            max_cycles=max_cycles,
            success_radius=success_radius,
        )
        # positions and velocities are unbounded (mpe2's spaces)
        self._obs_space = spaces.Box(-np.inf, np.inf, (self.layout.obs_dim,), np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.layout.state_dim,), np.float32)

    def set_positions(self, agents: Any = None, landmarks: Any = None) -> None:
        """Place agents ``[N, 2]`` (at rest) and/or landmarks ``[N, 2]``."""
        self.core.set_positions(agents, landmarks)

    def is_success(self) -> bool:
        """Every landmark has an agent within ``success_radius``."""
        return bool(self.core.success()[0])
