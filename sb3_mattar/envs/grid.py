"""Grid-world task families: discrete Spread-N and Gather-N (paper Tables 4 and 5).

Common rules (shared with Navigation, see :class:`GridCore`):

- the grid has ``grid_size x grid_size`` cells, row 0 is north; positions are ``(row, col)``.
- actions: 0 no-op, 1 north (row - 1), 2 south (row + 1), 3 west (col - 1), 4 east (col + 1);
  a move off the grid is unavailable in the action mask (and a no-op if taken anyway).
- an agent sees another entity only within its sight square (Chebyshev distance <= ``sight``).
- observation of agent i: own token ``[1, row/S, col/S]``, then one token per other agent
  (group ``"ally"``, agents in index order without i) and one per landmark (group ``"landmark"``),
  each ``[visible, d_row/S, d_col/S]`` relative to agent i, or all zeros when unseen.
  S = :attr:`GridCore.pos_scale` is a family-wide constant (20, the largest grid), so the token
  widths and the meaning of a feature are the same for every team size.
- state: one token per agent (group ``"agent"``) and per landmark, ``[1, row/S, col/S]``.
- reward 1 on the step that succeeds, and the episode ends there (terminated); otherwise 0 until
  the step limit, where the episode is truncated (not a terminal state).
- tests and demos can place entities: ``reset(options={"agents": [[r, c], ...], "landmarks": [[r, c], ...]})``
  or :meth:`GridCore.set_positions`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_mattar.common.layout import EntityGroup, EntityLayout
from sb3_mattar.envs.base import BatchedParallelEnv, BatchedTaskCore

N_BASIC_ACTIONS = 5
# row/col change of each action: no-op, north, south, west, east
MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
TOKEN_WIDTH = 3  # [flag, row, col]

# n_agents -> (grid size, sight, step limit), paper Appendix B as given in the issue
SPREAD_SIZES: dict[int, tuple[int, int, int]] = {
    2: (6, 5, 50),
    3: (8, 7, 50),
    4: (10, 9, 50),
    5: (10, 9, 50),
    6: (15, 14, 50),
    **dict.fromkeys(range(7, 11), (15, 14, 70)),
    11: (18, 17, 70),
    12: (18, 17, 70),
    15: (20, 19, 80),
}
GATHER_SIZES: dict[int, tuple[int, int, int]] = {
    **{n: SPREAD_SIZES[n] for n in range(2, 10)},
    **dict.fromkeys(range(10, 16), (20, 19, 80)),
}


class GridCore(BatchedTaskCore):
    """Batched grid world: ``n_agents`` agents and ``n_landmarks`` fixed landmarks in B copies.

    Arrays: ``pos [B, N, 2]`` and ``landmarks [B, L, 2]`` (int64 cells). Subclasses choose how
    moves resolve (:meth:`_resolve_moves`), what success is (:meth:`_success`), the reward
    (:meth:`_reward`) and where entities start (:meth:`_spawn`).

    :param n_agents: number of agents N.
    :param n_landmarks: number of landmarks L.
    :param grid_size: cells per side.
    :param sight: Chebyshev sight radius.
    :param episode_limit: step limit (the episode is truncated there).
    :param reach: Chebyshev distance at which an agent covers a landmark.
    """

    pos_scale: ClassVar[float] = 20.0
    landmark_group: ClassVar[str] = "landmark"
    # hide landmarks that no agent sees from the state too (Navigation's goal)
    hide_unseen_in_state: ClassVar[bool] = False

    def __init__(
        self,
        n_agents: int,
        n_landmarks: int,
        grid_size: int,
        sight: int,
        episode_limit: int,
        reach: int = 2,
        n_envs: int = 1,
        task_id: str | None = None,
    ) -> None:
        super().__init__(n_envs=n_envs, task_id=task_id)
        if n_agents < 1 or n_landmarks < 1:
            raise ValueError(f"need n_agents >= 1 and n_landmarks >= 1, got {n_agents} and {n_landmarks}")
        if not 1 <= grid_size <= self.pos_scale:
            raise ValueError(f"grid_size must be in [1, {self.pos_scale:g}] (the family's position scale), got {grid_size}")
        self.n_agents, self.n_landmarks = int(n_agents), int(n_landmarks)
        self.grid_size, self.sight, self.reach = int(grid_size), int(sight), int(reach)
        self.episode_limit = int(episode_limit)
        self.n_actions = N_BASIC_ACTIONS
        self.layout = self._make_layout()
        n, k = self.n_agents, self.n_agents - 1 + self.n_landmarks
        # entity index seen by agent i in token slot j: the other agents, then the landmarks
        others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._seen_idx = np.concatenate([others, np.tile(np.arange(n, n + self.n_landmarks), (n, 1))], axis=1)
        assert self._seen_idx.shape == (n, k)
        cells = np.stack(np.divmod(np.arange(self.grid_size**2), self.grid_size), axis=1)
        self._cells = cells.astype(np.int64)
        self.pos = np.zeros((self.n_envs, n, 2), dtype=np.int64)
        self.landmarks = np.zeros((self.n_envs, self.n_landmarks, 2), dtype=np.int64)

    def config(self) -> dict[str, Any]:
        return {
            "n_agents": self.n_agents,
            "n_landmarks": self.n_landmarks,
            "grid_size": self.grid_size,
            "sight": self.sight,
            "episode_limit": self.episode_limit,
            "reach": self.reach,
        }

    def _make_layout(self) -> EntityLayout:
        return EntityLayout(
            n_agents=self.n_agents,
            own_width=TOKEN_WIDTH,
            obs_groups=(
                EntityGroup("ally", self.n_agents - 1, TOKEN_WIDTH),
                EntityGroup(self.landmark_group, self.n_landmarks, TOKEN_WIDTH),
            ),
            state_groups=(
                EntityGroup("agent", self.n_agents, TOKEN_WIDTH),
                EntityGroup(self.landmark_group, self.n_landmarks, TOKEN_WIDTH),
            ),
            n_basic_actions=N_BASIC_ACTIONS,
            target_group=None,
            agent_state_group="agent",
        )

    # -- reset ----------------------------------------------------------------------------------
    def _reset_one(self, i: int, rng: np.random.Generator, options: dict[str, Any]) -> None:
        if "agents" in options or "landmarks" in options:
            self.set_positions(options.get("agents"), options.get("landmarks"), index=i)
            return
        self.pos[i], self.landmarks[i] = self._spawn(rng)

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Agents on distinct random cells; landmarks on distinct cells out of every agent's reach."""
        n_cells = self.grid_size**2
        if self.n_agents > n_cells:
            raise ValueError(f"{self.n_agents} agents do not fit on a {self.grid_size}x{self.grid_size} grid")
        for _ in range(1000):
            agents = self._cells[rng.choice(n_cells, self.n_agents, replace=False)]
            dist = np.abs(self._cells[:, None, :] - agents[None]).max(-1)  # [cells, N]
            free = np.flatnonzero((dist > self.reach).all(1))
            if len(free) >= self.n_landmarks:
                return agents, self._cells[rng.choice(free, self.n_landmarks, replace=False)]
        raise RuntimeError(
            f"could not place {self.n_landmarks} landmarks out of reach {self.reach} of {self.n_agents} agents "
            f"on a {self.grid_size}x{self.grid_size} grid"
        )

    def set_positions(self, agents: Any = None, landmarks: Any = None, index: int = 0) -> None:
        """Place agents ``[N, 2]`` and/or landmarks ``[L, 2]`` (``(row, col)`` cells) in copy ``index``."""
        for name, value, target in (("agents", agents, self.pos), ("landmarks", landmarks, self.landmarks)):
            if value is None:
                continue
            value = np.asarray(value, dtype=np.int64)
            if value.shape != target.shape[1:]:
                raise ValueError(f"{name} must have shape {target.shape[1:]} (row, col per entity), got {value.shape}")
            if value.min() < 0 or value.max() >= self.grid_size:
                size = self.grid_size
                raise ValueError(f"{name} positions must be cells of the {size}x{size} grid, got {value.tolist()}")
            target[index] = value

    # -- dynamics -------------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs, self.n_agents)
        # off-grid moves are clipped back: the same cell, i.e. a no-op
        target = np.clip(self.pos + MOVES[actions], 0, self.grid_size - 1)
        self.pos = self._resolve_moves(self.pos, target)
        self.t += 1
        success = self._success()
        reward = self._reward(success)
        truncated = (self.t >= self.episode_limit) & ~success
        return reward, success.copy(), truncated, success

    def _resolve_moves(self, pos: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Agents may share cells: every move happens."""
        return target

    def _reach_matrix(self) -> np.ndarray:
        """``[B, N, L]``: agent i is within reach of landmark l."""
        diff = self.pos[:, :, None, :] - self.landmarks[:, None, :, :]
        return np.abs(diff).max(-1) <= self.reach

    def _success(self) -> np.ndarray:
        raise NotImplementedError

    def _reward(self, success: np.ndarray) -> np.ndarray:
        return success.astype(np.float32)

    # -- views ----------------------------------------------------------------------------------
    def _entities(self) -> np.ndarray:
        """Agents then landmarks, ``[B, N + L, 2]``."""
        return np.concatenate([self.pos, self.landmarks], axis=1)

    def obs(self) -> np.ndarray:
        b, n = self.n_envs, self.n_agents
        scale = 1.0 / self.pos_scale
        out = np.empty((b, n, self.layout.obs_dim), dtype=np.float32)
        out[:, :, 0] = 1.0
        out[:, :, 1:3] = self.pos * scale
        # every other entity relative to each agent: [B, N, N-1+L, 2]
        rel = self._entities()[:, self._seen_idx] - self.pos[:, :, None, :]
        visible = np.abs(rel).max(-1) <= self.sight
        tokens = out[:, :, TOKEN_WIDTH:].reshape(b, n, -1, TOKEN_WIDTH)  # a view into out
        tokens[..., 0] = visible
        tokens[..., 1:] = rel * (visible * scale)[..., None]
        return out

    def state(self) -> np.ndarray:
        ent = self._entities()
        out = np.empty((self.n_envs, ent.shape[1], TOKEN_WIDTH), dtype=np.float32)
        out[..., 0] = 1.0
        out[..., 1:] = ent * (1.0 / self.pos_scale)
        if self.hide_unseen_in_state:
            diff = self.pos[:, :, None, :] - self.landmarks[:, None, :, :]
            seen = (np.abs(diff).max(-1) <= self.sight).any(1)  # [B, L]
            out[:, self.n_agents :] *= seen[..., None]
        return out.reshape(self.n_envs, -1)

    def action_mask(self) -> np.ndarray:
        row, col = self.pos[..., 0], self.pos[..., 1]
        mask = np.empty((self.n_envs, self.n_agents, N_BASIC_ACTIONS), dtype=np.int8)
        mask[..., 0] = 1
        mask[..., 1] = row > 0
        mask[..., 2] = row < self.grid_size - 1
        mask[..., 3] = col > 0
        mask[..., 4] = col < self.grid_size - 1
        return mask


class SpreadCore(GridCore):
    """Spread: N agents must cover N landmarks one-to-one (batched core of :class:`SpreadEnv`).

    Collision rule (no two agents ever share a cell): every agent proposes its target cell (its own
    cell for a no-op or an off-grid move). A move is cancelled, i.e. the agent stays where it was,
    when its target cell is also the final cell of another agent (another agent moving there, or
    staying there) or when two agents would swap cells. Cancelling a move can block another move
    into the cancelled agent's cell, so the rule is applied again until nothing changes (at most N
    rounds, vectorised over copies and agents). Chains and rotations into cells being vacated are
    allowed.

    Success: every agent is within reach (Chebyshev <= ``reach``) of a landmark and the landmarks
    can be matched one-to-one to distinct agents within reach (a perfect matching of the reach
    graph, checked with ``scipy.optimize.linear_sum_assignment`` only where every agent and every
    landmark has a partner in reach).
    """

    def __init__(self, n_agents: int, n_envs: int = 1, task_id: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("n_landmarks", n_agents)
        super().__init__(n_agents=n_agents, n_envs=n_envs, task_id=task_id, **kwargs)
        self._others = ~np.eye(self.n_agents, dtype=bool)

    def _resolve_moves(self, pos: np.ndarray, target: np.ndarray) -> np.ndarray:
        size = self.grid_size
        cur = pos[..., 0] * size + pos[..., 1]  # [B, N] cell index
        tgt = target[..., 0] * size + target[..., 1]
        swap = (tgt[:, :, None] == cur[:, None, :]) & (cur[:, :, None] == tgt[:, None, :]) & self._others
        tgt = np.where(swap.any(-1), cur, tgt)
        for _ in range(self.n_agents):
            clash = ((tgt[:, :, None] == tgt[:, None, :]) & self._others).any(-1) & (tgt != cur)
            if not clash.any():
                break
            tgt = np.where(clash, cur, tgt)
        return np.stack(np.divmod(tgt, size), axis=-1)

    def _success(self) -> np.ndarray:
        reach = self._reach_matrix()
        success = reach.any(2).all(1) & reach.any(1).all(1)
        for b in np.flatnonzero(success):
            rows, cols = linear_sum_assignment(reach[b], maximize=True)
            success[b] = bool(reach[b, rows, cols].all())
        return success


class GatherCore(GridCore):
    """Gather: N agents must all be within reach of one landmark (batched core of :class:`GatherEnv`).

    Agents may share cells. Success: every agent is within reach (Chebyshev <= ``reach``) of the landmark.
    """

    def __init__(self, n_agents: int, n_envs: int = 1, task_id: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("n_landmarks", 1)
        super().__init__(n_agents=n_agents, n_envs=n_envs, task_id=task_id, **kwargs)

    def _success(self) -> np.ndarray:
        return self._reach_matrix().all(axis=(1, 2))


def _grid_config(name: str, table: dict[int, tuple[int, int, int]], n_agents: int, **overrides: Any) -> dict[str, Any]:
    if n_agents in table:
        grid_size, sight, limit = table[n_agents]
    elif all(overrides.get(k) is not None for k in ("grid_size", "sight", "episode_limit")):
        grid_size, sight, limit = overrides["grid_size"], overrides["sight"], overrides["episode_limit"]
    else:
        raise ValueError(
            f"{name} has no default size for n_agents={n_agents} (sizes: {sorted(table)}); "
            "pass grid_size, sight and episode_limit"
        )
    config = {"grid_size": grid_size, "sight": sight, "episode_limit": limit}
    config.update({k: v for k, v in overrides.items() if v is not None})
    return config


class SpreadEnv(BatchedParallelEnv):
    """PettingZoo ``ParallelEnv`` of Spread-N (rules: module docstring and :class:`SpreadCore`).

    :param n_agents: number of agents and landmarks; the paper's sizes come from ``SPREAD_SIZES``.
    :param grid_size: override the grid size.
    :param sight: override the sight radius.
    :param episode_limit: override the step limit.
    :param reach: Chebyshev distance at which an agent covers a landmark.
    :param task_id: name of the task.
    """

    metadata = {"name": "mattar_spread", "render_modes": [], "is_parallelizable": True}
    core_cls = SpreadCore

    def __init__(
        self,
        n_agents: int = 4,
        grid_size: int | None = None,
        sight: int | None = None,
        episode_limit: int | None = None,
        reach: int = 2,
        task_id: str | None = None,
    ) -> None:
        config = _grid_config("Spread", SPREAD_SIZES, n_agents, grid_size=grid_size, sight=sight, episode_limit=episode_limit)
        super().__init__(task_id=task_id or f"mattar/Spread-{n_agents}-v0", n_agents=n_agents, reach=reach, **config)

    def set_positions(self, agents: Any = None, landmarks: Any = None) -> None:
        """Place agents ``[N, 2]`` and/or landmarks ``[N, 2]`` (cells ``(row, col)``)."""
        self.core.set_positions(agents, landmarks)


class GatherEnv(BatchedParallelEnv):
    """PettingZoo ``ParallelEnv`` of Gather-N (rules: module docstring and :class:`GatherCore`).

    :param n_agents: number of agents; the paper's sizes come from ``GATHER_SIZES``.
    :param grid_size: override the grid size.
    :param sight: override the sight radius.
    :param episode_limit: override the step limit.
    :param reach: Chebyshev distance at which an agent covers the landmark.
    :param task_id: name of the task.
    """

    metadata = {"name": "mattar_gather", "render_modes": [], "is_parallelizable": True}
    core_cls = GatherCore

    def __init__(
        self,
        n_agents: int = 4,
        grid_size: int | None = None,
        sight: int | None = None,
        episode_limit: int | None = None,
        reach: int = 2,
        task_id: str | None = None,
    ) -> None:
        config = _grid_config("Gather", GATHER_SIZES, n_agents, grid_size=grid_size, sight=sight, episode_limit=episode_limit)
        super().__init__(task_id=task_id or f"mattar/Gather-{n_agents}-v0", n_agents=n_agents, reach=reach, **config)

    def set_positions(self, agents: Any = None, landmarks: Any = None) -> None:
        """Place agents ``[N, 2]`` and/or the landmark ``[1, 2]`` (cells ``(row, col)``)."""
        self.core.set_positions(agents, landmarks)
