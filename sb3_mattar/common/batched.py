"""Batched task cores and the PettingZoo view of one copy.

A *core* simulates ``n_envs`` copies of one task at once with numpy arrays (positions ``[B, N, 2]``
and so on), so that a vectorised env is one numpy call per step. The PettingZoo
:class:`BatchedParallelEnv` is the ``n_envs=1`` case behind the dict API; :class:`TeamEnv` and
:class:`TeamVecEnv` talk to the core directly (no per-agent dicts on the hot path).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_mattar.common.layout import EntityLayout


class BatchedTaskCore(ABC):
    """``n_envs`` copies of one cooperative task, stepped together.

    Each copy has its own random generator, so copy ``i`` reset with seed ``s`` behaves exactly as
    a single env reset with seed ``s`` (the same trajectories under the same actions).

    :param n_envs: number of copies B.
    :param task_id: name of the task (usually its gymnasium id).
    """

    n_agents: int
    n_actions: int
    episode_limit: int
    layout: EntityLayout
    #: names of the numpy arrays that hold the copies' running episodes (saved by :meth:`get_state`);
    #: None: this core cannot save its running episodes (a restored run starts new ones)
    state_arrays: ClassVar[tuple[str, ...] | None] = None

    def __init__(self, n_envs: int = 1, task_id: str | None = None) -> None:
        if int(n_envs) < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        self.n_envs = int(n_envs)
        self.task_id = task_id
        self.t = np.zeros(self.n_envs, dtype=np.int64)
        self.rngs = [np.random.default_rng() for _ in range(self.n_envs)]

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """Constructor keyword arguments that rebuild this task (used to spawn more copies)."""

    def spawn(self, n_envs: int) -> BatchedTaskCore:
        """A fresh core of the same task with ``n_envs`` copies."""
        return type(self)(n_envs=n_envs, task_id=self.task_id, **self.config())

    def reset(
        self,
        indices: Sequence[int] | np.ndarray | None = None,
        seeds: Sequence[int | None] | None = None,
        options: Sequence[dict[str, Any] | None] | None = None,
    ) -> None:
        """Start new episodes in the copies ``indices`` (all by default).

        :param seeds: one seed (or None: keep the copy's generator going) per index.
        :param options: one options dict (or None) per index; see :meth:`_reset_one`.
        """
        idx = range(self.n_envs) if indices is None else [int(i) for i in indices]
        for k, i in enumerate(idx):
            seed = None if seeds is None else seeds[k]
            if seed is not None:
                self.rngs[i] = np.random.default_rng(seed)
            self.t[i] = 0
            self._reset_one(i, self.rngs[i], (options[k] if options is not None else None) or {})
        self._after_reset()

    def _after_reset(self) -> None:  # noqa: B027 - a hook: most cores need nothing here
        """Called once after the copies of a :meth:`reset` have their new episodes (e.g. to update tables of all
        copies at once, not once per copy)."""

    @abstractmethod
    def _reset_one(self, i: int, rng: np.random.Generator, options: dict[str, Any]) -> None:
        """Draw the start of copy ``i``."""

    # -- saving running episodes (checkpoints) ---------------------------------------------------
    def get_state(self) -> dict[str, Any] | None:
        """The running episodes of every copy and their random generators as plain data, or None if
        this core cannot save them (``state_arrays`` is None)."""
        if self.state_arrays is None:
            return None
        from sb3_mattar.common.serialization import generator_state

        return {
            "t": self.t.copy(),
            "rngs": [generator_state(g) for g in self.rngs],
            "arrays": {name: np.array(getattr(self, name)) for name in self.state_arrays},
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_state` returned (same task, same number of copies).

        Every field is checked (shape, dtype, finite values, step counts in ``[0, episode_limit]``)
        before anything is assigned, so a bad state raises a ValueError naming the field and
        leaves the env as it was.
        """
        from sb3_mattar.common.serialization import generator_from_state
        from sb3_mattar.common.validation import check_array

        if self.state_arrays is None:
            raise ValueError(f"{type(self).__name__} cannot restore running episodes")
        arrays, rngs = state["arrays"], state["rngs"]
        if sorted(arrays) != sorted(self.state_arrays) or len(rngs) != self.n_envs:
            raise ValueError(
                f"saved env state has arrays {sorted(arrays)} and {len(rngs)} copies; "
                f"{type(self).__name__} has {sorted(self.state_arrays)} and {self.n_envs}"
            )
        values = {}
        for name in self.state_arrays:
            target = getattr(self, name)
            values[name] = check_array(arrays[name], f"saved env state {name!r}", target.shape, target.dtype.kind)
        t = check_array(state["t"], "saved env state 't'", self.t.shape, "iu")
        if t.min() < 0 or t.max() > self.episode_limit:
            raise ValueError(f"saved env state 't' {t.tolist()} is outside [0, {self.episode_limit}]")
        generators = []
        for i, saved in enumerate(rngs):
            try:
                generators.append(generator_from_state(saved))
            except (TypeError, KeyError, ValueError) as e:
                what = f"{type(e).__name__}: {e}"
                raise ValueError(f"saved env state 'rngs'[{i}] is not a numpy random generator state ({what})") from e
        for name, value in values.items():
            getattr(self, name)[...] = value
        self.t[...] = t
        self.rngs = generators
        self._after_set_state()

    def _after_set_state(self) -> None:  # noqa: B027  (a hook: most cores derive nothing)
        """Recompute what derives from ``state_arrays`` (after :meth:`set_state`)."""

    @abstractmethod
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Apply joint actions ``[B, N]``; return ``(reward [B], terminated [B], truncated [B], success [B])``."""

    @abstractmethod
    def obs(self) -> np.ndarray:
        """Observations ``[B, N, obs_dim]`` float32 (a fresh array)."""

    @abstractmethod
    def state(self) -> np.ndarray:
        """States ``[B, state_dim]`` float32 (a fresh array)."""

    @abstractmethod
    def action_mask(self) -> np.ndarray:
        """Available actions ``[B, N, n_actions]`` int8 (a fresh array)."""


class BatchedParallelEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` over a one-copy :class:`BatchedTaskCore`.

    Agents are ``agent_0 ... agent_{N-1}``; every agent gets the team reward. Available actions
    come in ``infos[agent]["action_mask"]`` and from :meth:`action_mask`. The PettingZoo env is
    lenient: an unavailable move is a no-op (:class:`TeamEnv` rejects it instead). ``infos[agent]
    ["is_success"]`` is set on the step that ends the episode.

    Subclasses set ``core_cls`` and pass the task's keyword arguments to ``__init__``.
    """

    metadata: dict[str, Any] = {"name": "mattar_task", "render_modes": [], "is_parallelizable": True}
    core_cls: type[BatchedTaskCore]

    def __init__(self, task_id: str | None = None, **config: Any) -> None:
        self.core = self.core_cls(n_envs=1, task_id=task_id, **config)
        self.possible_agents = [f"agent_{i}" for i in range(self.core.n_agents)]
        self.agents: list[str] = []
        self.render_mode = None
        layout = self.core.layout
        self._obs_space = spaces.Box(-1.0, 1.0, (layout.obs_dim,), np.float32)
        self._act_space = spaces.Discrete(self.core.n_actions)
        self.state_space = spaces.Box(-1.0, 1.0, (layout.state_dim,), np.float32)

    # -- task description -----------------------------------------------------------------------
    @property
    def layout(self) -> EntityLayout:
        return self.core.layout

    @property
    def episode_limit(self) -> int:
        return self.core.episode_limit

    @property
    def task_id(self) -> str | None:
        return self.core.task_id

    def observation_space(self, agent: str) -> spaces.Box:
        # the same object on every call (PettingZoo seeds spaces and checks identity)
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    # -- PettingZoo API -------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        if seed is not None:
            # seed the spaces too, so sampled actions are reproducible (PettingZoo seed test)
            self._act_space.seed(seed)
        self.core.reset(seeds=[seed], options=[options])
        self.agents = list(self.possible_agents)
        obs, mask = self.core.obs()[0], self.core.action_mask()[0]
        infos = {a: {"action_mask": mask[i]} for i, a in enumerate(self.agents)}
        return {a: obs[i] for i, a in enumerate(self.agents)}, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on an ended episode: call reset() first")
        joint = np.fromiter((actions.get(a, 0) for a in self.possible_agents), np.int64, self.core.n_agents)
        joint = np.where((joint >= 0) & (joint < self.core.n_actions), joint, 0)
        reward, terminated, truncated, success = self.core.step(joint[None])
        obs, mask = self.core.obs()[0], self.core.action_mask()[0]
        agents = self.agents
        r, term, trunc = float(reward[0]), bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            infos = {a: {"action_mask": mask[i], "is_success": bool(success[0])} for i, a in enumerate(agents)}
            self.agents = []
        else:
            infos = {a: {"action_mask": mask[i]} for i, a in enumerate(agents)}
        return (
            {a: obs[i] for i, a in enumerate(agents)},
            dict.fromkeys(agents, r),
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            infos,
        )

    def state(self) -> np.ndarray:
        return self.core.state()[0]

    def action_mask(self, agent: str) -> np.ndarray:
        """Available actions of ``agent`` (int8, 1 = available)."""
        return self.core.action_mask()[0, self.possible_agents.index(agent)]

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None
