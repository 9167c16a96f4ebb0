"""Entity layouts: how a task's flat observations and state split into entity tokens.

A task declares an :class:`EntityLayout`. Each agent's flat observation is

    [own token (own_width)] + [group_1 tokens (count_1 * width_1)] + ... + [obs_global]

and the flat state is

    [state_group_1 tokens] + [state_group_2 tokens] + ... + [state_global]

Token widths are per entity *type* (the group ``name``) and must be equal across a task
family, so that a population-invariant network trained with 4 agents can read 7 agents.
Counts may differ from task to task. An unseen / absent entity is an all-zero token.

Actions are ``n_basic_actions`` fixed actions followed, optionally, by one action per token of
the observation group named ``target_group`` (SMAC's "attack enemy j").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

OWN = "own"


class LayoutError(ValueError):
    """A task's entity layout is malformed or does not match another task's layout."""


@dataclasses.dataclass(frozen=True)
class EntityGroup:
    """A group of ``count`` entity tokens of one type, each ``width`` features wide.

    :param name: entity type (``"ally"``, ``"landmark"``, ``"enemy"``, ``"agent"``...).
    :param count: number of tokens in this task.
    :param width: features per token; fixed for the entity type across a task family.
    """

    name: str
    count: int
    width: int

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise LayoutError(f"EntityGroup name must be a non-empty string, got {self.name!r}")
        if self.name == OWN:
            raise LayoutError(f"EntityGroup name {OWN!r} is reserved for the own token")
        if int(self.count) < 0 or int(self.width) < 1:
            raise LayoutError(
                f"EntityGroup {self.name!r}: count must be >= 0 and width >= 1, got count={self.count}, width={self.width}"
            )
        object.__setattr__(self, "count", int(self.count))
        object.__setattr__(self, "width", int(self.width))

    @property
    def size(self) -> int:
        return self.count * self.width


@dataclasses.dataclass(frozen=True)
class EntityLayout:
    """The entity layout of one task.

    :param n_agents: number of agents (rows of the team observation).
    :param own_width: width of each agent's own token.
    :param obs_groups: the other entity groups in each agent's observation, in order.
    :param state_groups: the entity groups of the state, in order.
    :param n_basic_actions: number of fixed actions (e.g. no-op and four moves).
    :param target_group: name of an observation group whose tokens are action targets, or None.
    :param agent_state_group: name of the state group whose i-th token describes agent i
        (the mixer reads it); its count must equal ``n_agents``.
    :param obs_global: width of global features at the end of each observation.
    :param state_global: width of global features at the end of the state.
    """

    n_agents: int
    own_width: int
    obs_groups: tuple[EntityGroup, ...]
    state_groups: tuple[EntityGroup, ...]
    n_basic_actions: int
    target_group: str | None = None
    agent_state_group: str | None = "agent"
    obs_global: int = 0
    state_global: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "obs_groups", tuple(_as_group(g) for g in self.obs_groups))
        object.__setattr__(self, "state_groups", tuple(_as_group(g) for g in self.state_groups))
        if self.n_agents < 1:
            raise LayoutError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.own_width < 1:
            raise LayoutError(f"own_width must be >= 1, got {self.own_width}")
        if self.n_basic_actions < 1:
            raise LayoutError(f"n_basic_actions must be >= 1, got {self.n_basic_actions}")
        for kind, groups in (("obs_groups", self.obs_groups), ("state_groups", self.state_groups)):
            names = [g.name for g in groups]
            if len(set(names)) != len(names):
                raise LayoutError(f"{kind} has duplicate group names: {names}")
        if self.target_group is not None and self.target_group not in self.obs_group_names:
            raise LayoutError(
                f"target_group {self.target_group!r} is not an observation group (groups: {self.obs_group_names})"
            )
        if self.agent_state_group is not None:
            if self.agent_state_group not in [g.name for g in self.state_groups]:
                raise LayoutError(
                    f"agent_state_group {self.agent_state_group!r} is not a state group "
                    f"(groups: {[g.name for g in self.state_groups]})"
                )
            count = self.state_group(self.agent_state_group).count
            if count != self.n_agents:
                raise LayoutError(
                    f"state group {self.agent_state_group!r} has {count} tokens but the task has {self.n_agents} agents"
                )

    # -- sizes --------------------------------------------------------------------------------
    @property
    def obs_group_names(self) -> list[str]:
        return [g.name for g in self.obs_groups]

    @property
    def obs_dim(self) -> int:
        return self.own_width + sum(g.size for g in self.obs_groups) + self.obs_global

    @property
    def state_dim(self) -> int:
        return sum(g.size for g in self.state_groups) + self.state_global

    @property
    def n_targets(self) -> int:
        return 0 if self.target_group is None else self.obs_group(self.target_group).count

    @property
    def n_actions(self) -> int:
        return self.n_basic_actions + self.n_targets

    def obs_group(self, name: str) -> EntityGroup:
        for g in self.obs_groups:
            if g.name == name:
                return g
        raise KeyError(f"no observation group {name!r} (groups: {self.obs_group_names})")

    def state_group(self, name: str) -> EntityGroup:
        for g in self.state_groups:
            if g.name == name:
                return g
        raise KeyError(f"no state group {name!r} (groups: {[g.name for g in self.state_groups]})")

    def widths(self) -> dict[str, int]:
        """Token width per entity type, over observation and state (state types prefixed ``state:``)."""
        out = {OWN: self.own_width, "obs_global": self.obs_global, "state_global": self.state_global}
        out.update({g.name: g.width for g in self.obs_groups})
        out.update({f"state:{g.name}": g.width for g in self.state_groups})
        return out

    # -- splitting -------------------------------------------------------------------------------
    def split_obs(self, obs: Any) -> tuple[Any, dict[str, Any], Any]:
        """Split observations ``[..., obs_dim]`` (numpy or torch) into tokens.

        :return: ``(own [..., own_width], {group: [..., count, width]}, global [..., obs_global])``
        """
        _check_last_dim(obs, self.obs_dim, "observation")
        own = obs[..., : self.own_width]
        return own, *_split_groups(obs, self.own_width, self.obs_groups)

    def split_state(self, state: Any) -> tuple[dict[str, Any], Any]:
        """Split states ``[..., state_dim]`` into ``({group: [..., count, width]}, global)``."""
        _check_last_dim(state, self.state_dim, "state")
        return _split_groups(state, 0, self.state_groups)

    # -- compatibility and serialisation ---------------------------------------------------------
    def check_compatible(self, other: EntityLayout, name: str = "task", other_name: str = "model") -> None:
        """Raise :class:`LayoutError` if a token width of an entity type differs between layouts.

        Counts may differ (that is what population invariance is for); widths may not.
        """
        mine, theirs = self.widths(), other.widths()
        for key in sorted(set(mine) | set(theirs)):
            if key in mine and key in theirs and mine[key] != theirs[key]:
                raise LayoutError(
                    f"entity type {key!r} has token width {mine[key]} in {name} but {theirs[key]} in {other_name}"
                )
        for kind, a, b in (
            ("observation entity types", self.obs_group_names, other.obs_group_names),
            ("state entity types", [g.name for g in self.state_groups], [g.name for g in other.state_groups]),
        ):
            if sorted(a) != sorted(b):
                raise LayoutError(f"{kind} differ: {sorted(a)} in {name} but {sorted(b)} in {other_name}")
        for attr in ("n_basic_actions", "target_group", "agent_state_group"):
            if getattr(self, attr) != getattr(other, attr):
                raise LayoutError(f"{attr} is {getattr(self, attr)!r} in {name} but {getattr(other, attr)!r} in {other_name}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable description (saved with a model)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EntityLayout:
        data = dict(data)
        data["obs_groups"] = tuple(EntityGroup(**g) for g in data.get("obs_groups", ()))
        data["state_groups"] = tuple(EntityGroup(**g) for g in data.get("state_groups", ()))
        return cls(**data)

    @classmethod
    def flat(cls, n_agents: int, obs_dim: int, state_dim: int, n_actions: int) -> EntityLayout:
        """Fallback for a task without a layout: each observation is one own token.

        The state is one global block, so the mixer has no per-agent state token. Such a task
        cannot transfer across team sizes.
        """
        return cls(
            n_agents=n_agents,
            own_width=obs_dim,
            obs_groups=(),
            state_groups=(),
            n_basic_actions=n_actions,
            agent_state_group=None,
            state_global=state_dim,
        )


def _as_group(g: EntityGroup | Mapping[str, Any] | Iterable[Any]) -> EntityGroup:
    if isinstance(g, EntityGroup):
        return g
    if isinstance(g, Mapping):
        return EntityGroup(**g)
    return EntityGroup(*g)


def _check_last_dim(x: Any, expected: int, what: str) -> None:
    if x.shape[-1] != expected:
        raise LayoutError(f"{what} has width {x.shape[-1]} but the entity layout declares {expected}")


def _split_groups(x: Any, start: int, groups: tuple[EntityGroup, ...]) -> tuple[dict[str, Any], Any]:
    out = {}
    for g in groups:
        block = x[..., start : start + g.size]
        out[g.name] = block.reshape(*block.shape[:-1], g.count, g.width)
        start += g.size
    return out, x[..., start:]
