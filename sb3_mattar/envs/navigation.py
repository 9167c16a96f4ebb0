"""Two-player Navigation, the paper's case study (Section 3, Figure 3).

Two agents start together at the centre cell of a 15x15 grid; a task is a goal cell. An agent
sees the goal (and the other agent) only within its sight square (Chebyshev <= 3); the state
shows the goal only while some agent sees it, so at the start neither observations nor state
reveal the task and a policy has to infer it from dynamics and reward. Agents may share cells.

Reward per step: ``-mean_i chebyshev(agent_i, goal) / grid_size``, plus ``success_bonus`` (1) on
the step where both agents are within reach (Chebyshev <= 1) of the goal; the episode terminates
there. Otherwise it is truncated after ``episode_limit`` (16) steps.

Why 16 steps: the longest direct route (to a corner goal) takes 8 moves, so 16 leaves room to
correct a route once the goal comes into sight, but not to search. Seeing the surroundings of
all eight source goals takes 16 moves of pure search (a square through (9, 9), (9, 5), (5, 5) and
(5, 9)) before the last approach, so a policy that does not know the task cannot reach every goal.
With 30 steps it could: the policy trained without z found every goal by searching, and success no
longer told whether the task representation was used (``docs/results.md``).

Source goals, five cells from the start (``mattar/Navigation-<k>-v0``), clockwise from north
(row 0 is north):

    0 N (2, 7), 1 NE (2, 12), 2 E (7, 12), 3 SE (12, 12), 4 S (12, 7), 5 SW (12, 2), 6 W (7, 2), 7 NW (2, 2)

Unseen goals (``mattar/Navigation-unseen-<k>-v0``): between source k and source k+1 (mod 8), two
fifths of the way, so source k is the nearest source (distance 2) and source k+1 the second
nearest (distance 3): 0 (2, 9), 1 (4, 12), 2 (9, 12), 3 (12, 10), 4 (12, 5), 5 (10, 2), 6 (5, 2), 7 (2, 4).
Any goal: ``gym.make("mattar/Navigation-v0", goal=(row, col))``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from sb3_mattar.common.batched import BatchedParallelEnv
from sb3_mattar.envs.grid import GridCore

GRID_SIZE = 15
START = (7, 7)
SOURCE_GOALS: tuple[tuple[int, int], ...] = ((2, 7), (2, 12), (7, 12), (12, 12), (12, 7), (12, 2), (7, 2), (2, 2))


def _between(a: tuple[int, int], b: tuple[int, int], fraction: float = 0.4) -> tuple[int, int]:
    return tuple(int(round(x + fraction * (y - x))) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


UNSEEN_GOALS: tuple[tuple[int, int], ...] = tuple(_between(SOURCE_GOALS[k], SOURCE_GOALS[(k + 1) % 8]) for k in range(8))


class NavigationCore(GridCore):
    """Batched Navigation (see the module docstring).

    :param goal: the goal cell ``(row, col)``.
    :param start: the start cell of both agents.
    :param success_bonus: reward added on success.
    """

    pos_scale: ClassVar[float] = float(GRID_SIZE)
    landmark_group: ClassVar[str] = "goal"
    hide_unseen_in_state: ClassVar[bool] = True

    def __init__(
        self,
        goal: tuple[int, int],
        start: tuple[int, int] = START,
        n_agents: int = 2,
        grid_size: int = GRID_SIZE,
        sight: int = 3,
        episode_limit: int = 16,
        reach: int = 1,
        success_bonus: float = 1.0,
        n_envs: int = 1,
        task_id: str | None = None,
    ) -> None:
        super().__init__(n_agents, 1, grid_size, sight, episode_limit, reach=reach, n_envs=n_envs, task_id=task_id)
        self.goal = _as_cell(goal, "goal", grid_size)
        self.start = _as_cell(start, "start", grid_size)
        if max(abs(self.goal[0] - self.start[0]), abs(self.goal[1] - self.start[1])) <= reach:
            raise ValueError(f"goal {self.goal} is within reach {reach} of the start {self.start}: it would be solved at once")
        self.success_bonus = float(success_bonus)

    def config(self) -> dict[str, Any]:
        config = super().config()
        del config["n_landmarks"]
        return dict(config, goal=self.goal, start=self.start, success_bonus=self.success_bonus)

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        size = self.grid_size
        start = self.start[0] * size + self.start[1]
        return np.full(self.n_agents, start), np.array([self.goal[0] * size + self.goal[1]])

    def _success(self) -> np.ndarray:
        return self._reach_matrix().all(axis=(1, 2))

    def _reward(self, success: np.ndarray) -> np.ndarray:
        dist = self._landmark_dist()[..., 0].mean(-1)
        return (self.success_bonus * success - dist / self.grid_size).astype(np.float32)


class NavigationEnv(BatchedParallelEnv):
    """PettingZoo ``ParallelEnv`` of two-player Navigation (see the module docstring).

    :param goal: goal cell ``(row, col)``; ``None`` takes source goal ``source``.
    :param source: index of a source goal (used when ``goal`` is None).
    :param sight: sight radius.
    :param episode_limit: step limit.
    :param task_id: name of the task.
    """

    metadata = {"name": "mattar_navigation", "render_modes": [], "is_parallelizable": True}
    core_cls = NavigationCore

    def __init__(
        self,
        goal: tuple[int, int] | None = None,
        source: int | None = None,
        sight: int = 3,
        episode_limit: int = 16,
        task_id: str | None = None,
    ) -> None:
        if goal is None:
            if source is None:
                raise ValueError("Navigation needs a goal=(row, col) or a source goal index source=0..7")
            if not 0 <= int(source) < len(SOURCE_GOALS):
                raise ValueError(f"source must be in 0..{len(SOURCE_GOALS) - 1}, got {source}")
            goal = SOURCE_GOALS[int(source)]
            task_id = task_id or f"mattar/Navigation-{int(source)}-v0"
        goal = _as_cell(goal, "goal", GRID_SIZE)
        task_id = task_id or f"mattar/Navigation-v0?goal={goal[0]},{goal[1]}"
        super().__init__(task_id=task_id, goal=goal, sight=sight, episode_limit=episode_limit)

    @property
    def goal(self) -> tuple[int, int]:
        return self.core.goal

    def set_positions(self, agents: Any = None) -> None:
        """Place both agents (``[2, 2]`` cells ``(row, col)``)."""
        self.core.set_positions(agents)


def _as_cell(cell: Any, name: str, grid_size: int) -> tuple[int, int]:
    arr = np.asarray(cell)
    if arr.shape != (2,) or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be a cell (row, col) of two integers, got {cell!r}")
    row, col = int(arr[0]), int(arr[1])
    if not (0 <= row < grid_size and 0 <= col < grid_size):
        raise ValueError(f"{name} {(row, col)} is off the {grid_size}x{grid_size} grid")
    return row, col
