"""Grid-world task families: discrete Spread-N and Gather-N (paper Tables 4 and 5).

Common rules (shared with Navigation, see :class:`GridCore`):

- the grid has ``grid_size x grid_size`` cells, row 0 is north; positions are ``(row, col)``.
- actions: 0 no-op, 1 north (row - 1), 2 south (row + 1), 3 west (col - 1), 4 east (col + 1);
  a move off the grid is unavailable in the action mask (and a no-op if taken anyway).
- moves: in Spread, agents that name the same cell stay put and every other agent moves, so swaps
  succeed and agents may come to share a cell (:class:`SpreadCore`); in Gather and Navigation every
  move happens.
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

import functools
from typing import Any, ClassVar

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore
from sb3_mattar.common.layout import EntityGroup, EntityLayout

N_BASIC_ACTIONS = 5
# row/col change of each action: no-op, north, south, west, east
MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
TOKEN_WIDTH = 3  # [flag, row, col]

# n_agents -> (grid size, sight, step limit): the grid-map table of the authors' public grid MPE code
# (docs/design.md lists it); Gather uses the same sizes up to 9 agents
SPREAD_SIZES: dict[int, tuple[int, int, int]] = {
    2: (6, 5, 50),
    3: (8, 7, 50),
    4: (10, 9, 50),
    5: (12, 11, 50),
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


@functools.cache
def grid_tables(grid_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lookup tables of a grid, indexed by cell ``row * grid_size + col``.

    :return: ``(row [C], col [C], next_cell [C, 5], chebyshev [C, C])``; ``next_cell`` is the cell
        an action leads to, with moves off the grid staying in place.
    """
    cells = np.arange(grid_size * grid_size)
    row, col = np.divmod(cells, grid_size)
    next_row = np.clip(row[:, None] + MOVES[None, :, 0], 0, grid_size - 1)
    next_col = np.clip(col[:, None] + MOVES[None, :, 1], 0, grid_size - 1)
    chebyshev = np.maximum(np.abs(row[:, None] - row[None, :]), np.abs(col[:, None] - col[None, :]))
    tables = (row, col, next_row * grid_size + next_col, chebyshev.astype(np.int16))
    for table in tables:
        table.flags.writeable = False  # shared between cores
    return tables


@functools.cache
def token_tables(grid_size: int, sight: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Entity tokens by cell, so that an observation is two table look-ups.

    :return: ``(own [C, 3], seen [C * C, 3])``: ``own[c] = [1, row/S, col/S]`` (also the state
        token), ``seen[a * C + b]`` the token of an entity on cell b seen from cell a:
        ``[1, d_row/S, d_col/S]`` within sight, else zeros.
    """
    row, col, _, chebyshev = grid_tables(grid_size)
    own = np.stack([np.ones_like(row), row, col], axis=-1).astype(np.float32)
    own[:, 1:] *= np.float32(scale)
    visible = (chebyshev <= sight).astype(np.float32)
    d_row = (row[None, :] - row[:, None]) * np.float32(scale)
    d_col = (col[None, :] - col[:, None]) * np.float32(scale)
    seen = np.stack([visible, d_row * visible, d_col * visible], axis=-1).reshape(-1, TOKEN_WIDTH) + 0.0  # no -0.0
    seen = seen.astype(np.float32)
    for table in (own, seen):
        table.flags.writeable = False
    return own, seen


class GridCore(BatchedTaskCore):
    """Batched grid world: ``n_agents`` agents and ``n_landmarks`` fixed landmarks in B copies.

    Entities live on cells ``row * grid_size + col``: ``cells [B, N + L]``, agents first
    (``agent_cells`` and ``landmark_cells`` are views); moves, distances and tokens are table
    look-ups (:func:`grid_tables`, :func:`token_tables`) over the index of every (agent, seen
    entity) pair, so a step is a handful of numpy calls whatever B and N. ``pos [B, N, 2]`` and
    ``landmarks [B, L, 2]`` are ``(row, col)`` copies. Subclasses choose how moves resolve
    (:meth:`_resolve_moves`), what success is (:meth:`_success`), the reward (:meth:`_reward`) and
    where entities start (:meth:`_spawn`).

    :param n_agents: number of agents N.
    :param n_landmarks: number of landmarks L.
    :param grid_size: cells per side.
    :param sight: Chebyshev sight radius.
    :param episode_limit: step limit (the episode is truncated there).
    :param reach: Chebyshev distance at which an agent covers a landmark.
    """

    pos_scale: ClassVar[float] = 20.0
    landmark_group: ClassVar[str] = "landmark"
    state_arrays: ClassVar[tuple[str, ...] | None] = ("cells",)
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
        self._row, self._col, self._next_cell, self._dist = grid_tables(self.grid_size)
        self._dist_flat = self._dist.reshape(-1)
        self._next_flat = self._next_cell.reshape(-1)
        # available actions by cell: those that lead to another cell, and the no-op
        self._mask_table = (self._next_cell != np.arange(self.grid_size**2)[:, None]).astype(np.int8)
        self._mask_table[:, 0] = 1
        n = self.n_agents
        # entity seen by agent i in token slot j: the other agents in index order, then the landmarks
        others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._seen_idx = np.concatenate([others, np.tile(np.arange(n, n + self.n_landmarks), (n, 1))], axis=1)
        self._own_token, self._seen_token = token_tables(self.grid_size, self.sight, 1.0 / self.pos_scale)
        self.cells = np.zeros((self.n_envs, n + self.n_landmarks), dtype=np.int64)
        self._update_pairs()

    @property
    def agent_cells(self) -> np.ndarray:
        """Cells of the agents ``[B, N]`` (a view into ``cells``)."""
        return self.cells[:, : self.n_agents]

    @property
    def landmark_cells(self) -> np.ndarray:
        """Cells of the landmarks ``[B, L]`` (a view into ``cells``)."""
        return self.cells[:, self.n_agents :]

    def _after_set_state(self) -> None:
        self._update_pairs()

    def _update_pairs(self) -> None:
        """Index every (agent, seen entity) pair, ``[B, N, N-1+L]``; call whenever ``cells`` change."""
        self._pairs = self.cells.take(self._seen_idx, axis=1)
        self._pairs += self.agent_cells[:, :, None] * self.grid_size**2

    def _landmark_dist(self) -> np.ndarray:
        """Chebyshev distance of every agent to every landmark, ``[B, N, L]``."""
        return self._dist_flat.take(self._pairs[:, :, self.n_agents - 1 :])

    @property
    def pos(self) -> np.ndarray:
        """Agent positions ``[B, N, 2]`` as ``(row, col)`` (a copy)."""
        return np.stack([self._row[self.agent_cells], self._col[self.agent_cells]], axis=-1)

    @property
    def landmarks(self) -> np.ndarray:
        """Landmark positions ``[B, L, 2]`` as ``(row, col)`` (a copy)."""
        return np.stack([self._row[self.landmark_cells], self._col[self.landmark_cells]], axis=-1)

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
    def _after_reset(self) -> None:
        # once for all the copies reset: once per copy would cost B^2 on a large batch
        self._update_pairs()

    def _reset_one(self, i: int, rng: np.random.Generator, options: dict[str, Any]) -> None:
        if "agents" in options or "landmarks" in options:
            self.set_positions(options.get("agents"), options.get("landmarks"), index=i)
            return
        self.agent_cells[i], self.landmark_cells[i] = self._spawn(rng)

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Agents on distinct random cells; landmarks on distinct cells out of every agent's reach."""
        n_cells = self.grid_size**2
        if self.n_agents > n_cells:
            raise ValueError(f"{self.n_agents} agents do not fit on a {self.grid_size}x{self.grid_size} grid")
        for _ in range(1000):
            agents = rng.choice(n_cells, self.n_agents, replace=False)
            free = np.flatnonzero((self._dist[:, agents] > self.reach).all(1))
            if len(free) >= self.n_landmarks:
                return agents, rng.choice(free, self.n_landmarks, replace=False)
        raise RuntimeError(
            f"could not place {self.n_landmarks} landmarks out of reach {self.reach} of {self.n_agents} agents "
            f"on a {self.grid_size}x{self.grid_size} grid"
        )

    def set_positions(self, agents: Any = None, landmarks: Any = None, index: int = 0) -> None:
        """Place agents ``[N, 2]`` and/or landmarks ``[L, 2]`` (``(row, col)`` cells) in copy ``index``."""
        for name, value, target in (("agents", agents, self.agent_cells), ("landmarks", landmarks, self.landmark_cells)):
            if value is None:
                continue
            value = np.asarray(value, dtype=np.int64)
            if value.shape != (target.shape[1], 2):
                raise ValueError(f"{name} must have shape {(target.shape[1], 2)} (row, col per entity), got {value.shape}")
            if value.min() < 0 or value.max() >= self.grid_size:
                size = self.grid_size
                raise ValueError(f"{name} positions must be cells of the {size}x{size} grid, got {value.tolist()}")
            target[index] = value[:, 0] * self.grid_size + value[:, 1]
        self._update_pairs()

    # -- dynamics -------------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs, self.n_agents)
        # off-grid moves lead back to the same cell, i.e. a no-op
        agents = self.agent_cells
        agents[:] = self._resolve_moves(agents, self._next_flat.take(agents * N_BASIC_ACTIONS + actions))
        self._update_pairs()
        self.t += 1
        success = self._success()
        reward = self._reward(success)
        truncated = (self.t >= self.episode_limit) & ~success
        return reward, success.copy(), truncated, success

    def _resolve_moves(self, cur: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Where the agents end up, ``[B, N]`` cells, given their cells and the cells their actions
        name (off-grid moves already name the agent's own cell). Here agents may share cells: every
        move happens (Gather, Navigation); :class:`SpreadCore` stops agents that name the same cell."""
        return target

    def _reach_matrix(self) -> np.ndarray:
        """``[B, N, L]``: agent i is within reach of landmark l."""
        return self._landmark_dist() <= self.reach

    def _success(self) -> np.ndarray:
        raise NotImplementedError

    def _reward(self, success: np.ndarray) -> np.ndarray:
        return success.astype(np.float32)

    # -- views ----------------------------------------------------------------------------------
    def obs(self) -> np.ndarray:
        b, n = self.n_envs, self.n_agents
        # np.take: much faster than fancy indexing on these small arrays
        own = self._own_token.take(self.agent_cells, axis=0)
        seen = self._seen_token.take(self._pairs, axis=0).reshape(b, n, -1)
        return np.concatenate([own, seen], axis=-1)

    def state(self) -> np.ndarray:
        out = self._own_token.take(self.cells, axis=0)  # [B, N+L, 3], a fresh array
        if self.hide_unseen_in_state:
            seen = (self._landmark_dist() <= self.sight).any(1)
            out[:, self.n_agents :] *= seen[..., None]
        return out.reshape(self.n_envs, -1)

    def action_mask(self) -> np.ndarray:
        return self._mask_table.take(self.agent_cells, axis=0)


class SpreadCore(GridCore):
    """Spread: N agents must cover N landmarks one-to-one (batched core of :class:`SpreadEnv`).

    Moves (the rule of the authors' grid MPE): every agent names a target cell (its own cell when it
    stays or its move is off the grid); all agents that name the same cell stay put; every other
    agent moves. The rule is applied once per step, not repeated: so two agents may swap cells, a
    rotation moves as a whole, and an agent may enter the cell of an agent that was stopped (the two
    then share it; behind a stopped head, a chain still moves up). Agents start on distinct cells,
    but may share one later.

    Success: every agent is within reach (Chebyshev <= ``reach``) of a landmark and the landmarks
    can be matched one-to-one to distinct agents within reach (a perfect matching of the reach
    graph, checked with ``scipy.optimize.linear_sum_assignment`` only where every agent and every
    landmark has a partner in reach). Agents on one cell count as distinct agents: each can take
    its own landmark.
    """

    def __init__(self, n_agents: int, n_envs: int = 1, task_id: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("n_landmarks", n_agents)
        super().__init__(n_agents=n_agents, n_envs=n_envs, task_id=task_id, **kwargs)

    def _resolve_moves(self, cur: np.ndarray, target: np.ndarray) -> np.ndarray:
        # how many agents of the copy name each agent's target cell, the agent itself included
        named = (target[:, :, None] == target[:, None, :]).sum(-1)
        return np.where(named == 1, target, cur)

    def _success(self) -> np.ndarray:
        reach = self._reach_matrix()
        success = reach.any(2).all(1) & reach.any(1).all(1)
        for b in np.flatnonzero(success):
            rows, cols = linear_sum_assignment(reach[b], maximize=True)
            success[b] = bool(reach[b, rows, cols].all())
        return success


class GatherCore(GridCore):
    """Gather: N agents must all be within reach of one landmark (batched core of :class:`GatherEnv`).

    Agents may share cells. Success: every agent is within reach (Chebyshev <= ``reach``) of the
    landmark. As in Spread, agents start on distinct cells and the landmark out of every agent's reach.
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
