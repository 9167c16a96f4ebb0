"""TeamEnv: a cooperative PettingZoo ``ParallelEnv`` as one gymnasium env for SB3.

Spaces::

    observation_space = Dict(obs=Box(-inf, inf, (n_agents, obs_dim)), state=Box(-inf, inf, (state_dim,)),
                             action_mask=MultiBinary((n_agents, n_actions)))
    action_space = MultiDiscrete([n_actions] * n_agents)

The reward is the team reward (a float), ``terminated`` and ``truncated`` stay apart (a time limit
is not a terminal state) and ``info["is_success"]`` is set on the step that ends the episode.

TeamEnv checks the task contract and raises :class:`TaskContractError` with what was expected and
what was found: agents with different rewards or a rewards dict that leaves out an agent that
acted, no ``state()`` or one that returns None, agents that leave mid-episode without action
masks, agents missing from ``possible_agents``, observation or state widths that do not match
the entity layout, an agent's observation whose shape differs from the first one seen (its
values are read flattened, so a reshape would mix them up), rewards that are not real numbers
(a size-1 array counts as its value; a string, None or a longer array does not), action masks
with values other than 0 / 1 or with no available action for an agent, and actions outside the
action mask. NaN or infinite observations, states and rewards raise
:class:`~sb3_mattar.common.validation.NonFiniteError`. Every message names the agent and the step.

What only a step can show is checked at the first step that shows it: the rewards (equal for
every agent, finite) exist once the env steps, so ``MATTAR(...)`` accepts a task whose agents get
different rewards and ``learn()`` stops at its first step with the error (building the model
does not step the env, which would consume its random stream).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_mattar.common.batched import BatchedParallelEnv
from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.validation import NonFiniteError, check_finite_array, check_mask, check_scalar, scalar_value

REWARD_TOLERANCE = 1e-6


class TaskContractError(ValueError):
    """A PettingZoo env breaks the cooperative task contract that TeamEnv needs."""


def team_spaces(layout: EntityLayout) -> tuple[spaces.Dict, spaces.MultiDiscrete]:
    """The SB3-facing observation and action spaces of a task with this layout."""
    obs_space = spaces.Dict(
        {
            "obs": spaces.Box(-np.inf, np.inf, (layout.n_agents, layout.obs_dim), np.float32),
            "state": spaces.Box(-np.inf, np.inf, (layout.state_dim,), np.float32),
            "action_mask": spaces.MultiBinary((layout.n_agents, layout.n_actions)),
        }
    )
    return obs_space, spaces.MultiDiscrete([layout.n_actions] * layout.n_agents)


def is_team_space(observation_space: spaces.Space, action_space: spaces.Space) -> bool:
    """True if the spaces have TeamEnv's shape (Dict with obs, state, action_mask; MultiDiscrete)."""
    return (
        isinstance(observation_space, spaces.Dict)
        and {"obs", "state", "action_mask"} <= set(observation_space.spaces)
        and isinstance(action_space, spaces.MultiDiscrete)
    )


def flat_layout(what: str, n_agents: int, obs_dim: int, state_dim: int, n_actions: int) -> EntityLayout:
    """The fallback of an env that declares no entity layout (one own token per observation), with a warning."""
    warnings.warn(
        f"{what} declares no entity layout: each agent's observation is read as one own token (EntityLayout.flat), "
        "so this task cannot transfer across team sizes",
        UserWarning,
        stacklevel=4,
    )
    return EntityLayout.flat(n_agents, obs_dim, state_dim, n_actions)


class TeamEnv(gym.Env):
    """A cooperative PettingZoo ``ParallelEnv`` as a gymnasium env with team spaces.

    :param parallel_env: the task: every agent gets the same reward and the env implements ``state()``.
    :param layout: its entity layout; default ``parallel_env.layout``, else a flat layout (one own
        token per observation) with a warning that the task cannot transfer across team sizes.
    :param task_id: name of the task; default ``parallel_env.task_id`` or the env's metadata name.
    :param episode_limit: maximum episode length; default from ``parallel_env.episode_limit``
        (or ``max_cycles`` / ``max_steps``). When given, TeamEnv truncates episodes at this length.
    :param invalid_action: what an action outside the action mask does: ``"raise"`` a
        :class:`TaskContractError` (default), or ``"noop"``: it becomes action 0 (for checkers that
        sample from the action space without masks, like gymnasium's and SB3's ``check_env``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        parallel_env: ParallelEnv,
        layout: EntityLayout | None = None,
        task_id: str | None = None,
        episode_limit: int | None = None,
        invalid_action: str = "raise",
    ) -> None:
        if invalid_action not in ("raise", "noop"):
            raise ValueError(f"invalid_action must be 'raise' or 'noop', got {invalid_action!r}")
        self.invalid_action = invalid_action
        for attr in ("possible_agents", "reset", "step", "action_space", "observation_space"):
            if not hasattr(parallel_env, attr):
                raise TypeError(f"TeamEnv needs a PettingZoo ParallelEnv (with {attr!r}), got {type(parallel_env).__name__}")
        self.parallel_env = parallel_env
        self.possible_agents = list(parallel_env.possible_agents)
        self.n_agents = len(self.possible_agents)
        self.render_mode = None
        self._check_has_state()
        self.n_actions = self._discrete_actions()
        self._own_limit = episode_limit is not None
        self.episode_limit = int(episode_limit) if episode_limit is not None else self._find_episode_limit()
        self.task_id = task_id or getattr(parallel_env, "task_id", None) or getattr(parallel_env, "metadata", {}).get("name")
        obs_dim = self._declared_obs_dim()
        state_dim = self._declared_state_dim()
        self.layout = self._resolve_layout(layout, obs_dim, state_dim)
        self.observation_space, self.action_space = team_spaces(self.layout)
        # our own batched families: step the core directly, no per-agent dicts
        self._core = parallel_env.core if isinstance(parallel_env, BatchedParallelEnv) else None
        self._mask: np.ndarray = np.ones((self.n_agents, self.n_actions), dtype=np.int8)
        self._agent_range = np.arange(self.n_agents)
        self._agent_index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self._t = 0
        self._live: list[str] = []
        self._has_masks = False
        self._mask_source: str | None = None
        # each agent's observation shape when first seen: a later change would reorder its flattened values
        self._obs_shapes: dict[str, tuple[int, ...]] = {}

    # -- construction checks --------------------------------------------------------------------
    def _check_has_state(self) -> None:
        state = getattr(self.parallel_env, "state", None)
        if not callable(state) or getattr(type(self.parallel_env), "state", None) is ParallelEnv.state:
            raise TaskContractError(
                f"{type(self.parallel_env).__name__} does not implement state(): TeamEnv needs the global state "
                "of the task for the mixer (expected a state() method returning a flat array, found none)"
            )

    def _discrete_actions(self) -> int:
        sizes = []
        for agent in self.possible_agents:
            space = self.parallel_env.action_space(agent)
            if not isinstance(space, spaces.Discrete):
                raise TaskContractError(f"agent {agent!r} has action space {space}; TeamEnv expects Discrete actions")
            sizes.append(int(space.n))
        if len(set(sizes)) != 1:
            found = dict(zip(self.possible_agents, sizes, strict=True))
            raise TaskContractError(f"expected the same number of actions for every agent, found {found}")
        return sizes[0]

    def _find_episode_limit(self) -> int:
        for source in (self.parallel_env, getattr(self.parallel_env, "unwrapped", None)):
            for attr in ("episode_limit", "max_cycles", "max_steps"):
                value = getattr(source, attr, None)
                if isinstance(value, (int, np.integer)) and value > 0:
                    return int(value)
        raise TaskContractError(
            f"cannot find the episode length of {type(self.parallel_env).__name__}: expected an attribute episode_limit "
            "(or max_cycles / max_steps); pass TeamEnv(..., episode_limit=T)"
        )

    def _declared_obs_dim(self) -> int:
        space = self.parallel_env.observation_space(self.possible_agents[0])
        if isinstance(space, spaces.Dict) and "observation" in space.spaces:
            space = space["observation"]
        if not isinstance(space, spaces.Box):
            raise TaskContractError(f"observation space {space} is not a Box (or a Dict with an 'observation' Box)")
        return int(np.prod(space.shape))

    def _declared_state_dim(self) -> int:
        space = getattr(self.parallel_env, "state_space", None)
        if isinstance(space, spaces.Box):
            return int(np.prod(space.shape))
        self.parallel_env.reset()  # no state_space: measure one state
        return int(self._call_state().size)

    def _resolve_layout(self, layout: EntityLayout | None, obs_dim: int, state_dim: int) -> EntityLayout:
        if layout is None:
            layout = getattr(self.parallel_env, "layout", None)
        if layout is None:
            return flat_layout(type(self.parallel_env).__name__, self.n_agents, obs_dim, state_dim, self.n_actions)
        if not isinstance(layout, EntityLayout):
            raise TypeError(f"layout must be an EntityLayout, got {type(layout).__name__}")
        for what, declared, found in (
            ("number of agents", layout.n_agents, self.n_agents),
            ("observation width", layout.obs_dim, obs_dim),
            ("state width", layout.state_dim, state_dim),
            ("number of actions", layout.n_actions, self.n_actions),
        ):
            if declared != found:
                raise TaskContractError(f"{what} of the env is {found} but the entity layout declares {declared}")
        return layout

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Start an episode: ``({"obs", "state", "action_mask"}, {})``."""
        super().reset(seed=seed)
        self._t = 0
        if self._core is not None:
            self._core.reset(seeds=[seed], options=[options])
            self.parallel_env.agents = list(self.possible_agents)
            return self._core_obs(), {}
        obs, infos = self.parallel_env.reset(seed=seed, options=options)
        self._live = list(self.parallel_env.agents)
        self._check_agents(self._live, "the env's agents at reset")
        self._has_masks = self._detect_masks(obs, infos)
        self._check_vanished(self._live, first=True)
        return self._team_obs(obs, infos), {}

    def step(self, actions: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One joint step: ``(observation, team reward, terminated, truncated, info)``.

        :param actions: one action per agent (``[n_agents]`` integers inside the action mask).
        """
        actions = self._check_actions(actions)
        self._t += 1
        if self._core is not None:
            return self._core_step(actions)
        stepped = self._live
        obs, rewards, terminations, truncations, infos = self.parallel_env.step(
            {a: int(actions[self._index(a)]) for a in stepped}
        )
        reward = self._team_reward(rewards)
        live = list(self.parallel_env.agents)
        self._check_agents(live, f"the env's agents after step {self._t}")
        ended = not live or all(terminations.get(a, False) or truncations.get(a, False) for a in stepped)
        terminated = ended and all(terminations.get(a, False) for a in stepped)
        truncated = ended and not terminated
        if not ended and self._own_limit and self._t >= self.episode_limit:
            truncated = True
        if not (terminated or truncated):
            self._check_vanished(live)
        self._live = live
        info: dict[str, Any] = {}
        if terminated or truncated:
            info["is_success"] = any(bool(infos.get(a, {}).get("is_success", False)) for a in stepped)
        return self._team_obs(obs, infos), reward, terminated, truncated, info

    def state(self) -> np.ndarray:
        return self._core.state()[0] if self._core is not None else self._call_state()

    def action_masks(self) -> np.ndarray:
        """Available actions ``[n_agents, n_actions]`` (bool), as sb3-contrib's MaskablePPO asks for."""
        return self._mask.astype(bool)

    def close(self) -> None:
        self.parallel_env.close()

    # -- fast path over a batched core ---------------------------------------------------------
    def _core_obs(self) -> dict[str, np.ndarray]:
        core = self._core
        self._mask = core.action_mask()[0]
        return {"obs": core.obs()[0], "state": core.state()[0], "action_mask": self._mask}

    def _core_step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        reward, terminated, truncated, success = self._core.step(actions[None])
        term, trunc = bool(terminated[0]), bool(truncated[0])
        info = {"is_success": bool(success[0])} if term or trunc else {}
        if term or trunc:
            self.parallel_env.agents = []
        return self._core_obs(), float(reward[0]), term, trunc, info

    # -- generic path ---------------------------------------------------------------------------
    def _index(self, agent: str) -> int:
        try:
            return self._agent_index[agent]
        except KeyError:
            raise TaskContractError(
                f"agent {agent!r} is not one of the env's possible_agents {self.possible_agents} (step {self._t}): "
                "every agent that acts must be listed in possible_agents"
            ) from None

    def _check_agents(self, agents: Any, what: str) -> None:
        unknown = [a for a in agents if a not in self._agent_index]
        if unknown:
            raise TaskContractError(
                f"{what} names agents {unknown} that are not in possible_agents {self.possible_agents} "
                f"(step {self._t}): every agent must be listed in possible_agents"
            )

    def _call_state(self) -> np.ndarray:
        try:
            state = self.parallel_env.state()
        except (NotImplementedError, AttributeError) as err:
            raise TaskContractError(
                f"{type(self.parallel_env).__name__}.state() failed ({type(err).__name__}: {err}); TeamEnv needs the "
                "global state of the task"
            ) from err
        if state is None:
            raise TaskContractError(
                f"{type(self.parallel_env).__name__}.state() returned None (step {getattr(self, '_t', 0)}); TeamEnv "
                "needs the global state of the task as a flat array"
            )
        return np.asarray(state, dtype=np.float32).reshape(-1)

    def _detect_masks(self, obs: dict[str, Any], infos: dict[str, Any]) -> bool:
        first = next(iter(obs.values()), None)
        if isinstance(first, dict) and "action_mask" in first:
            self._mask_source = "obs"
        elif any(isinstance(i, dict) and "action_mask" in i for i in infos.values()):
            self._mask_source = "info"
        elif callable(getattr(self.parallel_env, "action_mask", None)):
            self._mask_source = "method"
        else:
            self._mask_source = None
        return self._mask_source is not None

    def _agent_mask(self, agent: str, obs: Any, info: dict[str, Any]) -> np.ndarray | None:
        if self._mask_source == "obs":
            return obs["action_mask"]
        if self._mask_source == "info":
            return info.get("action_mask")
        if self._mask_source == "method":
            return self.parallel_env.action_mask(agent)
        return None

    def _check_vanished(self, live: list[str], first: bool = False) -> None:
        if self._has_masks:
            return
        gone = [a for a in (self.possible_agents if first else self._live) if a not in live]
        if gone:
            when = "at reset" if first else f"at step {self._t} while the episode goes on"
            raise TaskContractError(
                f"agents {gone} are missing {when} and the env provides no action masks: TeamEnv needs masks "
                "(observation dicts with 'action_mask', infos[agent]['action_mask'] or an action_mask(agent) method) "
                "to give absent agents only the no-op action"
            )

    def _team_obs(self, obs: dict[str, Any], infos: dict[str, Any]) -> dict[str, np.ndarray]:
        layout = self.layout
        team = np.zeros((self.n_agents, layout.obs_dim), dtype=np.float32)
        mask = np.zeros((self.n_agents, self.n_actions), dtype=np.int8)
        mask[:, 0] = 1  # absent agents: only the no-op
        for i, agent in enumerate(self.possible_agents):
            if agent not in obs:  # absent agent: zero observation, only the no-op
                continue
            o = obs[agent]
            agent_mask = self._agent_mask(agent, o, infos.get(agent, {}))
            o = np.asarray(o["observation"] if isinstance(o, dict) else o, dtype=np.float32)
            if o.size != layout.obs_dim:
                raise TaskContractError(
                    f"observation of agent {agent!r} has width {o.size} but the entity layout declares {layout.obs_dim}"
                )
            first = self._obs_shapes.setdefault(agent, o.shape)
            if o.shape != first:
                raise TaskContractError(
                    f"{self._name()}: observation of agent {agent!r} has shape {o.shape} at step {self._t}, but shape "
                    f"{first} when TeamEnv first saw it: its values are read in row-major order, so a reshaped or "
                    "transposed observation would put other values in the layout's slots. Return one shape throughout"
                )
            team[i] = o.reshape(-1)
            if agent_mask is None:
                mask[i] = 1
            else:
                agent_mask = np.asarray(agent_mask).reshape(-1)
                if agent_mask.size != self.n_actions:
                    raise TaskContractError(
                        f"action mask of agent {agent!r} has {agent_mask.size} entries at step {self._t}, expected "
                        f"{self.n_actions} (one per action)"
                    )
                mask[i] = agent_mask
        state = self._call_state()
        if state.size != layout.state_dim:
            raise TaskContractError(f"state has width {state.size} but the entity layout declares {layout.state_dim}")
        when = "at reset" if self._t == 0 else f"at step {self._t}"
        check_finite_array(team, f"{self._name()}: observation {when}", agent_axis=0, agents=self.possible_agents)
        check_finite_array(state, f"{self._name()}: state {when}")
        if self._has_masks:
            check_mask(mask, f"{self._name()}: action mask {when}", self.possible_agents, batched=False, exc=TaskContractError)
        self._mask = mask
        return {"obs": team, "state": state, "action_mask": mask}

    def _name(self) -> str:
        return f"task {self.task_id!r}" if self.task_id else type(self.parallel_env).__name__

    def _team_reward(self, rewards: dict[str, float]) -> float:
        missing = [a for a in self._live if a not in rewards]
        if missing:
            raise TaskContractError(
                f"the rewards of step {self._t} leave out agents {missing}: every agent that acted must get the team "
                f"reward (got rewards for {sorted(rewards)})"
            )
        self._check_agents(rewards, f"the rewards of step {self._t}")
        scalars = [scalar_value(rewards[a]) for a in self._live]
        if None in scalars:
            agent = self._live[scalars.index(None)]
            check_scalar(rewards[agent], f"{self._name()}: the reward of agent {agent!r} at step {self._t}", TaskContractError)
        values = np.array(scalars, dtype=np.float64)
        if values.size == 0:
            return 0.0
        if not np.isfinite(values).all():
            found = dict(zip(self._live, values.tolist(), strict=True))
            raise NonFiniteError(f"{self._name()}: rewards of step {self._t} are not finite: {found}")
        if values.max() - values.min() > REWARD_TOLERANCE * (1.0 + np.abs(values).max()):
            found = dict(zip(self._live, values.tolist(), strict=True))
            raise TaskContractError(
                f"agents received different rewards {found}: TeamEnv expects a cooperative task where every agent "
                "gets the same team reward"
            )
        return float(values[0])

    def _check_actions(self, actions: Any) -> np.ndarray:
        actions = np.asarray(actions)
        if actions.shape != (self.n_agents,) or actions.dtype.kind not in "iu":
            if actions.size != self.n_agents or actions.dtype.kind not in "iuf" or np.any(np.mod(actions, 1) != 0):
                raise TaskContractError(
                    f"expected {self.n_agents} integer actions (one per agent), got shape {actions.shape} of {actions.dtype}"
                )
            actions = actions.reshape(self.n_agents)
        actions = actions.astype(np.int64, copy=False)
        if actions.min() < 0 or actions.max() >= self.n_actions:
            raise TaskContractError(f"actions must be in [0, {self.n_actions}), got {actions.tolist()}")
        ok = self._mask[self._agent_range, actions]
        if not ok.all():
            if self.invalid_action == "noop":
                return np.where(ok, actions, 0)
            i = int(np.flatnonzero(ok == 0)[0])
            available = np.flatnonzero(self._mask[i]).tolist()
            raise TaskContractError(
                f"action {int(actions[i])} of agent {self.possible_agents[i]!r} is outside its action mask: "
                f"available actions are {available}"
            )
        return actions
