"""The MPE Spread task (mpe2 ``simple_spread`` with discrete actions) behind an entity layout.

Two implementations of one task:

- ``mattar/MPESpread-<N>-v0``: :class:`~sb3_mattar.envs.mpe_core.BatchedMPESpreadEnv`, mpe2's
  physics re-implemented as a batched numpy core (:class:`~sb3_mattar.envs.mpe_core.MPESpreadCore`),
  so TeamEnv / TeamVecEnv step every copy in one numpy call; it does not need mpe2.
- ``mattar/MPE2Spread-<N>-v0``: :class:`MPESpreadEnv` here, which runs mpe2 itself (the ``mpe``
  extra; mpe2 is imported only when such an env is built). Under the same seed and actions both
  give the same observations, states, rewards and successes (tests/test_mpe_core.py).

Observation of agent i: own token ``[vel (2), pos (2)]``, then N ``"landmark"`` tokens (landmark
position relative to agent i) and N-1 ``"ally"`` tokens (other agents relative to agent i).
mpe2's communication slots are dropped: its agents are silent, so they are always zero.
State: N ``"agent"`` tokens ``[pos (2), vel (2)]`` and N ``"landmark"`` tokens ``[pos (2)]``,
read from the simulated world. Every agent gets the same global reward (``local_ratio=0``: minus
the sum over landmarks of the distance to the nearest agent). All actions are always available;
the episode is truncated after ``max_cycles`` steps (25).

Success (``info["is_success"]`` on the last step): at that step every landmark has an agent within
``success_radius`` (0.1, mpe2's capture radius).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_mattar.common.layout import EntityGroup, EntityLayout

#: The mpe2 releases the ``MPE2Spread`` tasks are tested with (the ``mpe`` extra installs one of them).
#: mpe2 1.0 and 1.1 ship ``simple_spread_v3``; 1.2 replaced it with ``simple_spread_v4``, whose
#: episodes end the same way while ``terminate_on_success`` is off (as here).
SUPPORTED_MPE2 = ">=1.0,<1.3"
MPE_INSTALL_HINT = (
    f"mpe2 is needed for the MPE2Spread tasks (MPESpread runs without it): pip install 'sb3_mattar[mpe]' "
    f"(mpe2{SUPPORTED_MPE2})"
)
_SPREAD_MODULES = ("simple_spread_v4", "simple_spread_v3")  # newest first


def _import_simple_spread() -> Any:
    """mpe2's simple_spread module, whichever version of it the installed mpe2 ships.

    :raises ImportError: saying whether mpe2 is missing or has no simple_spread we know.
    """
    try:
        import mpe2
    except ImportError as err:
        raise ImportError(f"mpe2 is not installed. {MPE_INSTALL_HINT}") from err
    for name in _SPREAD_MODULES:
        if importlib.util.find_spec(f"mpe2.{name}") is not None:
            return importlib.import_module(f"mpe2.{name}")
    version = getattr(mpe2, "__version__", "unknown")
    raise ImportError(
        f"the installed mpe2 {version} has none of {', '.join(_SPREAD_MODULES)}; the MPE2Spread tasks "
        f"support mpe2{SUPPORTED_MPE2}: pip install 'mpe2{SUPPORTED_MPE2}' (MPESpread needs no mpe2)"
    )


def mpe_spread_layout(n_agents: int) -> EntityLayout:
    """The entity layout of simple_spread with ``n_agents`` agents and landmarks."""
    return EntityLayout(
        n_agents=n_agents,
        own_width=4,
        obs_groups=(EntityGroup("landmark", n_agents, 2), EntityGroup("ally", n_agents - 1, 2)),
        state_groups=(EntityGroup("agent", n_agents, 4), EntityGroup("landmark", n_agents, 2)),
        n_basic_actions=5,
        target_group=None,
        agent_state_group="agent",
    )


class MPESpreadEnv(ParallelEnv):
    """mpe2 ``simple_spread`` (``_v3`` or ``_v4``, discrete actions) as a cooperative task with an entity layout.

    The env of the ``mattar/MPE2Spread-<N>-v0`` ids, for those who want mpe2 itself; the
    ``mattar/MPESpread-<N>-v0`` ids use the faster numpy core (module docstring).

    :param n_agents: number of agents and landmarks N.
    :param max_cycles: steps per episode (the episode is truncated there).
    :param success_radius: distance at which a landmark counts as covered for ``is_success``.
    :param task_id: name of the task.
    :param kwargs: more keyword arguments of mpe2's ``simple_spread_v*.parallel_env``.
    """

    metadata = {"name": "mattar_mpe_spread", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        n_agents: int = 3,
        max_cycles: int = 25,
        success_radius: float = 0.1,
        task_id: str | None = None,
        **kwargs: Any,
    ) -> None:
        simple_spread = _import_simple_spread()
        kwargs = {"local_ratio": 0.0, **kwargs}
        self._env = simple_spread.parallel_env(N=n_agents, continuous_actions=False, max_cycles=max_cycles, **kwargs)
        self._world = self._env.unwrapped.world
        self.n_agents = int(n_agents)
        self.episode_limit = int(max_cycles)
        self.success_radius = float(success_radius)
        self.task_id = task_id or f"mattar/MPE2Spread-{n_agents}-v0"
        self.layout = mpe_spread_layout(self.n_agents)
        self.possible_agents = list(self._env.possible_agents)
        self.agents: list[str] = []
        self.render_mode = None
        # mpe2 obs: [vel 2, pos 2, landmarks 2N, others 2(N-1), comm 2(N-1)]; keep all but comm
        self._obs_width = self.layout.obs_dim
        self._obs_space = spaces.Box(-np.inf, np.inf, (self._obs_width,), np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.layout.state_dim,), np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._env.action_space(agent)

    def _strip(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {a: o[: self._obs_width].astype(np.float32) for a, o in obs.items()}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        obs, infos = self._env.reset(seed=seed, options=options)
        self.agents = list(self._env.agents)
        return self._strip(obs), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terminations, truncations, infos = self._env.step(actions)
        self.agents = list(self._env.agents)
        if not self.agents:
            success = self.is_success()
            infos = {a: {**info, "is_success": success} for a, info in infos.items()}
        return self._strip(obs), rewards, terminations, truncations, infos

    def is_success(self) -> bool:
        """Every landmark has an agent within ``success_radius``."""
        agents = np.array([a.state.p_pos for a in self._world.agents])
        landmarks = np.array([lm.state.p_pos for lm in self._world.landmarks])
        dist = np.linalg.norm(landmarks[:, None, :] - agents[None, :, :], axis=-1)
        return bool((dist.min(1) < self.success_radius).all())

    def state(self) -> np.ndarray:
        agents = [np.concatenate([a.state.p_pos, a.state.p_vel]) for a in self._world.agents]
        landmarks = [lm.state.p_pos for lm in self._world.landmarks]
        return np.concatenate(agents + landmarks).astype(np.float32)

    def render(self) -> None:
        return None

    def close(self) -> None:
        self._env.close()
