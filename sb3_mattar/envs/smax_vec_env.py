"""SMAXVecEnv: n_envs copies of one SMAX map stepped in one jitted, vmapped JAX call, as an SB3 VecEnv.

It is a :class:`~sb3_mattar.common.vec_env.TeamVecEnv` over :class:`~sb3_mattar.envs.smax.SMAXCore`,
so it keeps that contract exactly: TeamEnv's Dict observation space (obs, state, action_mask),
``MultiDiscrete`` actions, auto-reset with ``infos[i]["terminal_observation"]``,
``infos[i]["TimeLimit.truncated"]``, ``infos[i]["is_success"]`` (battle won) and
``infos[i]["episode"]`` at episode end, and ``get_attr("layout" | "episode_limit" | "task_id")``.
The core resets ended copies inside the jitted step, so auto-reset costs no second call.

``make_team_vec_env("mattar/SMAX-3m-v0", n_envs=64)`` gives the same env (a TeamVecEnv over the same core).
"""

from __future__ import annotations

from sb3_mattar.common.vec_env import TeamVecEnv
from sb3_mattar.envs.smax import DEFAULT_EPISODE_LIMIT, SMAXCore


class SMAXVecEnv(TeamVecEnv):
    """``n_envs`` copies of a SMAX map as one SB3 VecEnv (one JAX call per step).

    :param map_name: SMAC-style map name (see :data:`~sb3_mattar.envs.smax.SMAX_MAPS`), or a ready
        :class:`~sb3_mattar.envs.smax.SMAXCore` (then ``n_envs`` must match it or it is spawned).
    :param n_envs: number of copies.
    :param episode_limit: steps after which an episode is truncated.
    :param enemy_attack_mode: the heuristic enemy's target choice, ``"closest"`` or ``"random"``.
    :param task_id: name of the task (its gymnasium id by default).
    """

    core: SMAXCore

    def __init__(
        self,
        map_name: str | SMAXCore = "3m",
        n_envs: int = 1,
        episode_limit: int = DEFAULT_EPISODE_LIMIT,
        enemy_attack_mode: str = "closest",
        task_id: str | None = None,
    ) -> None:
        if isinstance(map_name, SMAXCore):
            core = map_name
        elif isinstance(map_name, str):
            core = SMAXCore(map_name, n_envs, task_id, episode_limit, enemy_attack_mode)
        else:
            raise TypeError(f"map_name must be a SMAX map name (str) or a SMAXCore, got {type(map_name).__name__}")
        super().__init__(core, n_envs=n_envs)

    @property
    def map_name(self) -> str:
        return self.core.map_name
