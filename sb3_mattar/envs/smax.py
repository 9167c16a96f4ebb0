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

import functools
import io
import re
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore
from sb3_mattar.common.layout import EntityGroup, EntityLayout

# SMAX's unit types, in SMAX's index order; the one-hot in every token runs over all six.
SMAX_UNIT_TYPES = ("marine", "marauder", "stalker", "zealot", "zergling", "hydralisk")
# SMAC's map-name letters -> SMAX unit type index
_UNIT_LETTERS = {"m": 0, "s": 2, "z": 3}
N_UNIT_TYPES = len(SMAX_UNIT_TYPES)
N_BASIC_ACTIONS = 5  # SMAX: 0-3 move (diagonal directions rotated), 4 stop; attacks follow
STOP_ACTION = 4  # the no-op of a dead agent
OWN_WIDTH = 5 + N_UNIT_TYPES
UNIT_WIDTH = 9 + N_UNIT_TYPES
STATE_UNIT_WIDTH = 7 + N_UNIT_TYPES
DEFAULT_EPISODE_LIMIT = 100  # SMAX's max_steps

# The paper's maps that SMAX can express (Tables 1 and 3; 3s4z and 3s5z_vs_3s7z from Table 6 / Figure 4).
SMAX_MARINE_MAPS = (
    "3m", "4m", "5m", "6m", "7m", "8m", "9m", "10m",
    "4m_vs_5m", "5m_vs_6m", "6m_vs_7m", "7m_vs_8m", "8m_vs_9m", "9m_vs_10m", "10m_vs_11m", "10m_vs_12m",
)  # fmt: skip
SMAX_SZ_MAPS = ("1s8z", "1s9z", "2s3z", "2s8z", "2s9z", "3s4z", "3s5z", "3s5z_vs_3s6z", "3s5z_vs_3s7z", "7s3z")
SMAX_MAPS = SMAX_MARINE_MAPS + SMAX_SZ_MAPS

# Transfer profiles: the paper's source tasks and its unseen tasks (Table 3: marines, Table 1: stalkers/zealots).
SMAX_MARINE_SOURCES = ("5m", "5m_vs_6m", "8m_vs_9m", "10m_vs_11m")
SMAX_MARINE_UNSEEN = ("3m", "4m", "4m_vs_5m", "6m", "6m_vs_7m", "7m", "7m_vs_8m", "8m", "9m", "9m_vs_10m", "10m", "10m_vs_12m")
SMAX_SZ_SOURCES = ("2s3z", "3s5z", "3s5z_vs_3s6z")
SMAX_SZ_UNSEEN = ("1s8z", "1s9z", "2s8z", "2s9z", "7s3z")
# also unseen in the paper, outside Table 1: Table 6 (3s4z) and Figure 4c (3s5z_vs_3s7z)
SMAX_SZ_EXTRA_UNSEEN = ("3s4z", "3s5z_vs_3s7z")
SMAX_FAMILIES = {
    "smax-marines": {"sources": SMAX_MARINE_SOURCES, "unseen": SMAX_MARINE_UNSEEN},
    "smax-sz": {"sources": SMAX_SZ_SOURCES, "unseen": SMAX_SZ_UNSEEN},
}

_INSTALL_HINT = "SMAX needs JaxMARL: pip install 'sb3_mattar[smax]'"


def smax_env_id(map_name: str) -> str:
    """The gymnasium id of a SMAX map, e.g. ``mattar/SMAX-3m-v0``."""
    return f"mattar/SMAX-{map_name}-v0"


# -- map names -------------------------------------------------------------------------------------
def parse_map(map_name: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Unit types (SMAX indices) of the allies and the enemies of a SMAC-style map name.

    ``"5m_vs_6m"`` -> 5 marines against 6; ``"2s3z"`` -> 2 stalkers and 3 zealots on each side.

    :param map_name: a map name made of ``<count><m|s|z>`` parts, optionally ``<allies>_vs_<enemies>``.
    :return: ``(ally unit types, enemy unit types)``
    """
    if not isinstance(map_name, str):
        raise TypeError(f"map_name must be a str, got {type(map_name).__name__}")
    if map_name.upper().startswith("MMM"):
        raise ValueError(
            f"SMAX cannot express the MMM series ({map_name!r}): it needs medivacs (healing units), "
            f"and SMAX has no medivac. SMAX unit types: {', '.join(SMAX_UNIT_TYPES)}"
        )
    sides = map_name.split("_vs_")
    if len(sides) > 2 or not all(re.fullmatch(r"(\d+[msz])+", side) for side in sides):
        raise ValueError(
            f"unknown SMAX map {map_name!r}: expected SMAC-style names like '3m', '5m_vs_6m', '2s3z', "
            f"'3s5z_vs_3s6z' (letters m marine, s stalker, z zealot); the paper's maps: {', '.join(SMAX_MAPS)}"
        )
    teams = tuple(_parse_team(side) for side in sides)
    allies, enemies = teams if len(teams) == 2 else (teams[0], teams[0])
    if not allies or not enemies:
        raise ValueError(f"SMAX map {map_name!r} needs at least one unit on each side")
    return allies, enemies


def _parse_team(spec: str) -> tuple[int, ...]:
    types: list[int] = []
    for count, letter in re.findall(r"(\d+)([msz])", spec):
        types += [_UNIT_LETTERS[letter]] * int(count)
    return tuple(types)


def smax_layout(map_name: str) -> EntityLayout:
    """The entity layout of a SMAX map (needs no JAX)."""
    allies, enemies = parse_map(map_name)
    n_allies, n_enemies = len(allies), len(enemies)
    return EntityLayout(
        n_agents=n_allies,
        own_width=OWN_WIDTH,
        obs_groups=(EntityGroup("ally", n_allies - 1, UNIT_WIDTH), EntityGroup("enemy", n_enemies, UNIT_WIDTH)),
        state_groups=(EntityGroup("agent", n_allies, STATE_UNIT_WIDTH), EntityGroup("enemy", n_enemies, STATE_UNIT_WIDTH)),
        n_basic_actions=N_BASIC_ACTIONS,
        target_group="enemy",
        agent_state_group="agent",
    )


# -- the JAX simulator -----------------------------------------------------------------------------
@functools.cache
def _import_jax() -> tuple[Any, Any, Any]:
    # jaxmarl prints about optional submodules on import, and one of its modules resets sys.stdout
    # and sys.stderr to sys.__stdout__ / sys.__stderr__: silence the prints, then restore all four
    saved = sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__
    sys.stdout = sys.__stdout__ = io.StringIO()
    try:
        import jax
        import jax.numpy as jnp
        from jaxmarl.environments import smax as jaxmarl_smax
    except ImportError as exc:
        raise ImportError(f"{_INSTALL_HINT} ({exc})") from exc
    finally:
        sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__ = saved
    return jax, jnp, jaxmarl_smax


class SMAXSimulator:
    """Jitted, vmapped SMAX functions of one map: a batched reset and a batched auto-reset step.

    Build it with :func:`get_simulator`, which caches one per configuration so that JAX compiles
    each (map, batch size) once per process. ``reset(keys)`` returns ``(keys, states, views)``;
    ``step(keys, states, actions)`` returns ``(keys, states, views, final_views, reward, terminated,
    truncated, won)``, where copies whose episode ended are already reset in ``states``/``views``
    and ``final_views`` are the views at the end of the step. A view is ``(obs [B, n, obs_dim],
    state [B, state_dim], action mask [B, n, n_actions])``.

    :param map_name: SMAC-style map name.
    :param episode_limit: steps after which an episode is truncated.
    :param enemy_attack_mode: the heuristic enemy's target choice, ``"closest"`` or ``"random"``.
    """

    def __init__(self, map_name: str, episode_limit: int = DEFAULT_EPISODE_LIMIT, enemy_attack_mode: str = "closest") -> None:
        jax, jnp, jaxmarl_smax = _import_jax()
        if int(episode_limit) < 1:
            raise ValueError(f"episode_limit must be >= 1, got {episode_limit}")
        if enemy_attack_mode not in ("closest", "random"):
            raise ValueError(f"enemy_attack_mode must be 'closest' or 'random', got {enemy_attack_mode!r}")
        allies, enemies = parse_map(map_name)
        self.map_name = map_name
        self.episode_limit = int(episode_limit)
        self.layout = smax_layout(map_name)
        self.n_allies, self.n_enemies = len(allies), len(enemies)
        scenario = jaxmarl_smax.Scenario(
            unit_types=jnp.array(allies + enemies, dtype=jnp.uint8),
            num_allies=self.n_allies,
            num_enemies=self.n_enemies,
            smacv2_position_generation=False,
            smacv2_unit_type_generation=False,
        )
        self.env = jaxmarl_smax.HeuristicEnemySMAX(
            scenario=scenario, max_steps=self.episode_limit, attack_mode=enemy_attack_mode
        )
        self._jax, self._jnp = jax, jnp
        # for observer i, the other allies in index order (a static gather index)
        self._ally_index = np.array(
            [[j for j in range(self.n_allies) if j != i] for i in range(self.n_allies)], dtype=np.int32
        )
        self.reset = jax.jit(jax.vmap(self._reset_one))
        self.step = jax.jit(jax.vmap(self._step_one))

    # -- one copy (vmapped above) --------------------------------------------------------------
    def _reset_one(self, key: Any) -> tuple[Any, Any, tuple]:
        key, reset_key = self._jax.random.split(key)
        _, state = self.env.reset(reset_key)
        return key, self._strong(state), self._observe(state.state)

    def _step_one(self, key: Any, state: Any, actions: Any) -> tuple:
        jnp = self._jnp
        key, step_key = self._jax.random.split(key)
        joint = {agent: actions[i] for i, agent in enumerate(self.env.agents)}
        _, state, rewards, _, _ = self.env.step_env(step_key, state, joint)
        state = self._strong(state)
        alive = state.state.unit_alive
        allies_dead = ~jnp.any(alive[: self.n_allies])
        enemies_dead = ~jnp.any(alive[self.n_allies :])
        terminated = allies_dead | enemies_dead
        truncated = (state.state.step >= self.episode_limit) & ~terminated
        won = enemies_dead & ~allies_dead
        # every ally gets the same team reward in SMAX
        reward = rewards[self.env.agents[0]].astype(jnp.float32)
        final = self._observe(state.state)
        # auto-reset inside the same call: no second dispatch for ended episodes
        reset_key, reset_state, reset_view = self._reset_one(key)
        done = terminated | truncated
        key, state, view = self._jax.tree.map(
            lambda a, b: jnp.where(done, a, b), (reset_key, reset_state, reset_view), (key, state, final)
        )
        return key, state, view, final, reward, terminated, truncated, won

    def _strong(self, tree: Any) -> Any:
        # SMAX types some state leaves weakly at reset but not after a step: one type for both
        # keeps JAX from compiling the step a second time
        jnp = self._jnp
        return self._jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), tree)

    # -- features ------------------------------------------------------------------------------
    def _observe(self, s: Any) -> tuple[Any, Any, Any]:
        """``(obs [n_allies, obs_dim], state [state_dim], action mask [n_allies, n_actions])`` of a SMAX state."""
        jnp, env, na = self._jnp, self.env, self.n_allies
        types = s.unit_types.astype(jnp.int32)
        alive = s.unit_alive
        health = s.unit_health / env.unit_type_health[types]
        cooldown = jnp.clip(s.unit_weapon_cooldowns / env.unit_type_weapon_cooldowns[types], 0.0, 1.0)
        one_hot = self._jax.nn.one_hot(types, N_UNIT_TYPES)
        move = s.prev_movement_actions
        size = jnp.array([env.map_width, env.map_height], dtype=jnp.float32)
        alive_f = alive.astype(jnp.float32)

        # own tokens [na, OWN_WIDTH]
        own = jnp.concatenate(
            [alive_f[:na, None], health[:na, None], s.unit_positions[:na] / size, cooldown[:na, None], one_hot[:na]], axis=-1
        )
        own = own * alive_f[:na, None]

        # tokens of every unit as seen by every ally [na, n_units, UNIT_WIDTH]
        sight = env.unit_type_sight_ranges[types[:na]][:, None]
        rel = s.unit_positions[None, :, :] - s.unit_positions[:na, None, :]
        dist = jnp.linalg.norm(rel, axis=-1)
        visible = (dist < sight) & alive[None, :] & alive[:na, None]
        in_range = (dist < env.unit_type_attack_ranges[types[:na]][:, None]) & visible
        n_units = alive.shape[0]
        per_unit = jnp.concatenate([health[:, None], move, cooldown[:, None], one_hot], axis=-1)  # what anyone sees of unit j
        tokens = jnp.concatenate(
            [
                visible[..., None],
                in_range[..., None],
                jnp.broadcast_to(per_unit[None, :, :1], (na, n_units, 1)),
                rel / sight[..., None],
                (dist / sight)[..., None],
                jnp.broadcast_to(per_unit[None, :, 1:], (na, n_units, per_unit.shape[-1] - 1)),
            ],
            axis=-1,
        ).astype(jnp.float32)
        tokens = jnp.clip(tokens * visible[..., None], -1.0, 1.0)
        ally_tokens = tokens[jnp.arange(na)[:, None], self._ally_index]  # [na, na-1, W]
        enemy_tokens = tokens[:, na:]
        obs = jnp.concatenate([own, ally_tokens.reshape(na, -1), enemy_tokens.reshape(na, -1)], axis=-1)

        # state tokens [n_units, STATE_UNIT_WIDTH]
        centred = jnp.clip((s.unit_positions - size / 2) / (size / 2), -1.0, 1.0)
        state_tokens = jnp.concatenate([alive_f[:, None], health[:, None], centred, cooldown[:, None], move, one_hot], axis=-1)
        state = (state_tokens * alive_f[:, None]).reshape(-1)

        # available actions: moves if alive, stop always, attack enemy j if alive and in range
        basic = jnp.concatenate(
            [jnp.broadcast_to(alive[:na, None], (na, N_BASIC_ACTIONS - 1)), jnp.ones((na, 1), dtype=bool)], axis=-1
        )
        mask = jnp.concatenate([basic, in_range[:, na:]], axis=-1).astype(jnp.int8)
        return obs.astype(jnp.float32), state.astype(jnp.float32), mask


@functools.cache
def get_simulator(
    map_name: str, episode_limit: int = DEFAULT_EPISODE_LIMIT, enemy_attack_mode: str = "closest"
) -> SMAXSimulator:
    """The (cached) simulator of a map: one per configuration and process, so JAX compiles once."""
    return SMAXSimulator(map_name, episode_limit, enemy_attack_mode)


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
    jax, _, _ = _import_jax()
    return np.stack([np.asarray(jax.random.PRNGKey(int(s) % (2**32))) for s in seeds])


def _to_host(tree: Any) -> Any:
    """Copy JAX arrays to numpy in one transfer (writable copies)."""
    jax, _, _ = _import_jax()
    return jax.tree.map(np.array, jax.device_get(tree))


def _scatter(target: Any, source: Any, idx: np.ndarray) -> Any:
    """A copy of ``target`` with rows ``idx`` taken from ``source`` (numpy pytrees of one structure and shape)."""
    jax, _, _ = _import_jax()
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
