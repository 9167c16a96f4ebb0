"""The paper's SMAC series on JaxMARL's SMAX: marines and stalkers/zealots as one task family.

SMAC needs StarCraft II; JaxMARL's SMAX (``pip install 'sb3_mattar[smax]'``) is a SMAC-like
micromanagement simulator in JAX that runs on a CPU. Our allies are learning agents, the enemies
follow SMAX's heuristic (attack the closest unit in range, else walk towards the enemy).

Map names follow SMAC: ``3m``, ``5m_vs_6m``, ``2s3z``, ``3s5z_vs_3s6z``... (``m`` marine, ``s``
stalker, ``z`` zealot; stalkers come before zealots in unit order). The MMM series needs medivacs
(healers), which SMAX does not simulate, so ``MMM*`` names raise a :class:`ValueError`.

Entity layout (the same token widths for every SMAX map, so both series share one model):

- own token: ``[alive, health, x, y, weapon cooldown, unit type one-hot (6)]``
- ``ally`` / ``enemy`` tokens: ``[visible, in my attack range, health, dx, dy, distance, last move x,
  last move y, weapon cooldown, unit type one-hot (6)]``, positions relative to the observer and
  divided by its sight range; an unseen or dead unit is an all-zero token.
- state tokens ``agent`` (ally i) and ``enemy``: ``[alive, health, x, y (centred, in [-1, 1]),
  weapon cooldown, last move x, last move y, unit type one-hot (6)]``; dead units are zero tokens.
- actions: SMAX's 5 basic actions (0-3 move, 4 stop), then "attack enemy j" for every enemy token j
  (``target_group="enemy"``).

Dead agents stay in the episode (in ``agents``) with an all-zero observation and only the stop
action (4) available: it is their no-op. Every agent gets SMAX's team reward (damage dealt,
normalised, plus 1 for a won battle). ``terminated`` = one side is wiped out; ``truncated`` = the
episode limit (100 steps by default, SMAX's) was reached first; ``is_success`` = battle won (all
enemies dead, at least one ally alive).

This module imports neither JAX nor JaxMARL until a simulator is built, so registering the ids is free.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore
from sb3_mattar.envs.smax_maps import (
    DEFAULT_EPISODE_LIMIT,
    N_BASIC_ACTIONS,
    N_UNIT_TYPES,
    SMAX_FAMILIES,
    SMAX_MAPS,
    SMAX_MARINE_MAPS,
    SMAX_MARINE_SOURCES,
    SMAX_MARINE_UNSEEN,
    SMAX_SZ_EXTRA_UNSEEN,
    SMAX_SZ_MAPS,
    SMAX_SZ_SOURCES,
    SMAX_SZ_UNSEEN,
    SMAX_UNIT_TYPES,
    STOP_ACTION,
    parse_map,
    smax_env_id,
    smax_layout,
)
from sb3_mattar.envs.smax_simulator import SMAXSimulator, get_simulator, import_jax


# -- numpy-facing batched core ---------------------------------------------------------------------
class SMAXCore(BatchedTaskCore):
    """``n_envs`` copies of one SMAX map as numpy arrays; a step is one jitted, vmapped JAX call.

    Copy ``i`` reset with seed ``s`` plays exactly as a single env reset with seed ``s``. The JAX
    step resets a copy as soon as its episode ends; :meth:`obs`, :meth:`state` and
    :meth:`action_mask` still show the copy's final step until :meth:`reset` asks for the new
    episode, which then costs no JAX call (unless a seed is given). So the ``step`` then
    ``reset(ended)`` protocol of :class:`~sb3_mattar.common.batched.BatchedTaskCore` (used by
    :class:`~sb3_mattar.common.vec_env.TeamVecEnv`) runs one JAX call per step.

    Nothing is compiled before the first :meth:`reset`, so a throwaway core (e.g. one that is only
    spawned from) is free.

    :param map_name: SMAC-style map name (see :data:`SMAX_MAPS`).
    :param n_envs: number of copies.
    :param task_id: name of the task (its gymnasium id by default).
    :param episode_limit: steps after which an episode is truncated.
    :param enemy_attack_mode: the heuristic enemy's target choice, ``"closest"`` or ``"random"``.
    """

    def __init__(
        self,
        map_name: str = "3m",
        n_envs: int = 1,
        task_id: str | None = None,
        episode_limit: int = DEFAULT_EPISODE_LIMIT,
        enemy_attack_mode: str = "closest",
    ) -> None:
        super().__init__(n_envs=n_envs, task_id=task_id if task_id is not None else smax_env_id(map_name))
        self.sim = get_simulator(map_name, int(episode_limit), enemy_attack_mode)
        self.map_name = map_name
        self.layout = self.sim.layout
        self.n_agents = self.layout.n_agents
        self.n_actions = self.layout.n_actions
        self.episode_limit = self.sim.episode_limit
        self.enemy_attack_mode = enemy_attack_mode
        layout, n = self.layout, self.n_envs
        # host copies of what the agents see: (obs, state, action mask); zeros until the first reset
        self._views = (
            np.zeros((n, self.n_agents, layout.obs_dim), np.float32),
            np.zeros((n, layout.state_dim), np.float32),
            np.zeros((n, self.n_agents, self.n_actions), np.int8),
        )
        self._next_views = self._views  # the views of the episodes JAX already started
        self._pending = np.zeros(n, dtype=bool)  # ended copies that JAX has reset already
        self._keys: Any = None  # JAX keys and states; None until the first reset
        self._states: Any = None

    def config(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this task (with ``task_id`` and ``n_envs``)."""
        return {"map_name": self.map_name, "episode_limit": self.episode_limit, "enemy_attack_mode": self.enemy_attack_mode}

    def reset(
        self,
        indices: Sequence[int] | np.ndarray | None = None,
        seeds: Sequence[int | None] | None = None,
        options: Sequence[dict[str, Any] | None] | None = None,
    ) -> None:
        """Start new episodes in the copies ``indices`` (all by default).

        :param seeds: one seed (or None: keep the copy's key stream going) per index.
        :param options: ignored (SMAX has no reset options); accepted for the common core API.
        """
        idx = np.arange(self.n_envs) if indices is None else np.asarray(indices, dtype=np.int64).reshape(-1)
        seeds = [None] * idx.size if seeds is None else list(seeds)
        if len(seeds) != idx.size:
            raise ValueError(f"got {len(seeds)} seeds for {idx.size} copies to reset")
        if self._states is None:  # first reset: JAX starts an episode in every copy
            self._keys, self._states, views = self.sim.reset(
                _keys_from_seeds(np.random.SeedSequence().generate_state(self.n_envs))
            )
            self._next_views = _to_host(views)
            self._pending[:] = True
        # copies whose new episode JAX has already started (at the end of their last step) and
        # that ask for no seed just show it; the others are reset in JAX now
        ready = np.array([s is None for s in seeds], dtype=bool) & self._pending[idx]
        self._views = _scatter(self._views, self._next_views, idx[ready])
        self._pending[idx[ready]] = False
        if not ready.all():
            self._reset_in_jax(idx[~ready], [s for s, r in zip(seeds, ready, strict=True) if not r])
        self.t[idx] = 0

    def _reset_in_jax(self, idx: np.ndarray, seeds: list[int | None]) -> None:
        """Reset copies ``idx`` in one JAX call (over all copies, so one compiled shape serves every reset)."""
        keys = np.array(self._keys)
        for i, seed in zip(idx, seeds, strict=True):
            if seed is not None:
                keys[i] = _keys_from_seeds([seed])[0]
        new_keys, new_states, views = _to_host(self.sim.reset(keys))
        self._keys, self._states = _scatter(_to_host((self._keys, self._states)), (new_keys, new_states), idx)
        self._views = _scatter(self._views, views, idx)
        self._next_views = _scatter(self._next_views, views, idx)
        self._pending[idx] = False

    def _reset_one(self, i: int, rng: np.random.Generator, options: dict[str, Any]) -> None:
        raise NotImplementedError("SMAXCore resets all requested copies at once in reset()")

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Apply joint actions ``[n_envs, n_agents]``; the views show the end of this step.

        :return: ``(reward [B], terminated [B], truncated [B], success [B])``
        """
        if self._states is None:
            raise RuntimeError("SMAXCore.step() called before reset()")
        actions = self._check_actions(actions)
        self._keys, self._states, next_views, *rest = self.sim.step(self._keys, self._states, actions)
        self._next_views, self._views, reward, term, trunc, won = _to_host((next_views, *rest))
        self._pending = term | trunc
        self.t += 1
        return reward, term, trunc, won

    def obs(self) -> np.ndarray:
        """Observations ``[B, n_agents, obs_dim]`` float32 (a fresh array)."""
        return self._views[0].copy()

    def state(self) -> np.ndarray:
        """States ``[B, state_dim]`` float32 (a fresh array)."""
        return self._views[1].copy()

    def action_mask(self) -> np.ndarray:
        """Available actions ``[B, n_agents, n_actions]`` int8 (a fresh array)."""
        return self._views[2].copy()

    def _check_actions(self, actions: Any) -> np.ndarray:
        actions = np.asarray(actions)
        if actions.shape != (self.n_envs, self.n_agents):
            raise ValueError(f"actions must have shape {(self.n_envs, self.n_agents)} (n_envs, n_agents), got {actions.shape}")
        if actions.dtype.kind not in "iu" and (actions.dtype.kind != "f" or np.any(np.mod(actions, 1) != 0)):
            raise ValueError(f"actions must be integers, got {actions.dtype} values {actions.tolist()}")
        actions = actions.astype(np.int32)
        if actions.min() < 0 or actions.max() >= self.n_actions:
            raise ValueError(f"actions must lie in [0, {self.n_actions}) on {self.map_name}, got {actions.tolist()}")
        return actions


def _keys_from_seeds(seeds: Sequence[int] | np.ndarray) -> np.ndarray:
    """``jax.random.PRNGKey(seed)`` of each seed, as a numpy ``[len(seeds), 2]`` uint32 array."""
    jax, _, _ = import_jax()
    return np.stack([np.asarray(jax.random.PRNGKey(int(s) % (2**32))) for s in seeds])


def _to_host(tree: Any) -> Any:
    """Copy JAX arrays to numpy in one transfer (writable copies)."""
    jax, _, _ = import_jax()
    return jax.tree.map(np.array, jax.device_get(tree))


def _scatter(target: Any, source: Any, idx: np.ndarray) -> Any:
    """A copy of ``target`` with rows ``idx`` taken from ``source`` (numpy pytrees of one structure and shape)."""
    jax, _, _ = import_jax()
    if len(idx) == 0:
        return target

    def put(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = np.array(a)
        a[idx] = b[idx]
        return a

    return jax.tree.map(put, target, source)


# -- PettingZoo ------------------------------------------------------------------------------------
class SMAXParallelEnv(BatchedParallelEnv):
    """A SMAX map as a cooperative PettingZoo ``ParallelEnv`` with an entity layout.

    Agents are ``agent_0 ... agent_{n-1}`` (our allies). Dead agents stay in ``agents`` until the
    episode ends, with a zero observation and only the stop action (4) available. Available actions
    come in ``infos[agent]["action_mask"]`` and from :meth:`action_mask`; an unavailable action is
    simply ineffective in SMAX (an attack out of range does nothing, the dead do not move).
    ``infos[agent]["is_success"]`` (battle won) is set on the step that ends the episode.

    :param map_name: SMAC-style map name (see :data:`SMAX_MAPS`).
    :param episode_limit: steps after which an episode is truncated (SMAX's 100 by default).
    :param enemy_attack_mode: the heuristic enemy's target choice, ``"closest"`` or ``"random"``.
    :param task_id: name of the task (its gymnasium id by default).
    """

    metadata: dict[str, Any] = {"name": "mattar_smax", "render_modes": [], "is_parallelizable": True}
    core_cls = SMAXCore
    core: SMAXCore

    def __init__(
        self,
        map_name: str = "3m",
        episode_limit: int = DEFAULT_EPISODE_LIMIT,
        enemy_attack_mode: str = "closest",
        task_id: str | None = None,
    ) -> None:
        super().__init__(task_id=task_id, map_name=map_name, episode_limit=episode_limit, enemy_attack_mode=enemy_attack_mode)
        self.map_name = map_name


# -- gymnasium ids ---------------------------------------------------------------------------------
# the paper's MMM series: registered only to say clearly why they cannot be made
SMAX_UNSUPPORTED_MAPS = ("MMM", "MMM0", "MMM1", "MMM2", "MMM3", "MMM4", "MMM5", "MMM6")


def make_unsupported_map(map_name: str, **kwargs: Any) -> None:
    """Gymnasium entry point of the MMM ids: raises the reason (SMAX has no medivac)."""
    parse_map(map_name)
    raise ValueError(f"SMAX cannot express map {map_name!r}")  # pragma: no cover - parse_map raised


def smax_tasks() -> dict[str, tuple[type[SMAXParallelEnv], dict[str, Any]]]:
    """The task table entries ``mattar/SMAX-<map>-v0`` of every map of :data:`SMAX_MAPS` (imports no JAX).

    :mod:`sb3_mattar.envs` adds them to its task table, so ``make_parallel_env``, ``gym.make``
    (a TeamEnv, truncated by the env itself: no gymnasium TimeLimit) and ``make_team_vec_env`` (a
    :class:`~sb3_mattar.common.vec_env.TeamVecEnv` over the batched JAX core) find them.
    """
    return {smax_env_id(map_name): (SMAXParallelEnv, {"map_name": map_name}) for map_name in SMAX_MAPS}


def unsupported_smax_ids() -> dict[str, str]:
    """Gymnasium id -> map name of the MMM maps: registered only so that making one says why it cannot be."""
    return {smax_env_id(map_name): map_name for map_name in SMAX_UNSUPPORTED_MAPS}


__all__ = [
    "DEFAULT_EPISODE_LIMIT",
    "N_BASIC_ACTIONS",
    "N_UNIT_TYPES",
    "STOP_ACTION",
    "SMAX_FAMILIES",
    "SMAX_MAPS",
    "SMAX_MARINE_MAPS",
    "SMAX_MARINE_SOURCES",
    "SMAX_MARINE_UNSEEN",
    "SMAX_SZ_EXTRA_UNSEEN",
    "SMAX_SZ_MAPS",
    "SMAX_SZ_SOURCES",
    "SMAX_SZ_UNSEEN",
    "SMAX_UNIT_TYPES",
    "SMAXCore",
    "SMAXParallelEnv",
    "SMAXSimulator",
    "get_simulator",
    "parse_map",
    "smax_env_id",
    "smax_layout",
]
