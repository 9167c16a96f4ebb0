"""The JAX side of the SMAX family: JaxMARL's SMAX, vmapped over copies, behind a plain numpy interface.

:func:`get_simulator` builds (and caches) one :class:`SMAXSimulator` per map and settings; JAX and
JaxMARL are imported only then, so registering the ``mattar/SMAX-*`` ids stays free.
"""

from __future__ import annotations

import functools
import io
import sys
from typing import Any

import numpy as np

from sb3_mattar.envs.smax_maps import (
    DEFAULT_EPISODE_LIMIT,
    INSTALL_HINT,
    N_BASIC_ACTIONS,
    N_UNIT_TYPES,
    parse_map,
    smax_layout,
)


@functools.cache
def import_jax() -> tuple[Any, Any, Any]:
    # jaxmarl prints about optional submodules on import, and one of its modules resets sys.stdout
    # and sys.stderr to sys.__stdout__ / sys.__stderr__: silence the prints, then restore all four
    saved = sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__
    sys.stdout = sys.__stdout__ = io.StringIO()
    try:
        import jax
        import jax.numpy as jnp
        from jaxmarl.environments import smax as jaxmarl_smax
    except ImportError as exc:
        raise ImportError(f"{INSTALL_HINT} ({exc})") from exc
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
        jax, jnp, jaxmarl_smax = import_jax()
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
