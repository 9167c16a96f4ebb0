"""The model's task registry: what it knows of every task (id, entity layout, representation z).

Sources get the rows of one fixed orthonormal basis (:func:`source_representation`); a task
``adapt()`` registers gets its inferred z. :func:`check_task_layout` says whether a task fits the
model's networks, :func:`resolve_task` which registered task an observation comes from.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from sb3_mattar.common.layout import EntityLayout, LayoutError
from sb3_mattar.mattar.task_rep import orthonormal_representations


@dataclasses.dataclass
class TaskInfo:
    """What the model knows about one task (saved with the model).

    :param task_id: the task's id.
    :param layout: its entity layout.
    :param z: its representation ``[task_rep_dim]`` (fixed for sources, inferred by ``adapt`` otherwise).
    :param is_source: whether it is a source task (policy trained on it with a fixed z).
    :param episode_limit: its episode length limit, when known.
    """

    task_id: str
    layout: EntityLayout
    z: np.ndarray
    is_source: bool
    episode_limit: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (what a saved model holds)."""
        return {
            "task_id": self.task_id,
            "layout": self.layout.to_dict(),
            "z": np.asarray(self.z, dtype=np.float32).tolist(),
            "is_source": bool(self.is_source),
            "episode_limit": None if self.episode_limit is None else int(self.episode_limit),
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "task") -> TaskInfo:
        """The inverse of :meth:`to_dict`, checked: a ValueError names ``where`` and the field."""
        if not isinstance(data, dict) or not {"task_id", "layout", "z", "is_source"} <= set(data):
            raise ValueError(f"{where} must be an object with task_id, layout, z and is_source, got {data!r:.200}")
        try:
            layout = EntityLayout.from_dict(data["layout"])
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}.layout is not a valid entity layout: {e}") from e
        z = data["z"]
        if not isinstance(z, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in z):
            raise ValueError(f"{where}.z must be a list of numbers")
        z = np.asarray(z, dtype=np.float32)
        if not np.isfinite(z).all():
            raise ValueError(f"{where}.z holds NaN or infinite values")
        limit = data.get("episode_limit")
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
            raise ValueError(f"{where}.episode_limit must be an int >= 1 or null, got {limit!r}")
        if not isinstance(data["is_source"], bool) or not isinstance(data["task_id"], str):
            raise ValueError(f"{where}: task_id must be a string and is_source a bool")
        return cls(data["task_id"], layout, z, data["is_source"], limit)


def source_representation(index: int, dim: int, seed: int) -> np.ndarray:
    """z of the ``index``-th source: a row of one fixed Gram-Schmidt basis, so all sources stay orthonormal.

    :param index: how many sources came before this one.
    :param dim: dimension m of z (``task_rep_dim``).
    :param seed: the model's basis seed (``z_seed``): the same for every source of a model.
    """
    if index >= dim:
        raise ValueError(
            f"{index + 1} source tasks but task_rep_dim={dim}: orthogonal task representations "
            "need task_rep_dim >= number of sources"
        )
    return orthonormal_representations(dim, dim, seed=seed)[index]


def check_task_layout(model_layout: EntityLayout, layout: EntityLayout, task_id: str) -> None:
    """Raise a LayoutError unless a task of ``layout`` can run through networks built for ``model_layout``.

    Entity layouts transfer across team sizes; a flat layout (no entity tokens) only to the same
    team size and state width, since the mixer then reads the state as one vector.
    """
    layout.check_compatible(model_layout, name=f"task {task_id!r}", other_name="the model")
    if model_layout.agent_state_group is None and (
        layout.n_agents != model_layout.n_agents or layout.state_dim != model_layout.state_dim
    ):
        raise LayoutError(
            f"task {task_id!r} has a flat layout with {layout.n_agents} agents and state width {layout.state_dim}, "
            f"the model has {model_layout.n_agents} and {model_layout.state_dim}: without an entity "
            "layout the mixer cannot change team size"
        )


def registered_task(registry: Mapping[str, TaskInfo], task_id: str) -> TaskInfo:
    """The registry entry of ``task_id``; a KeyError naming the known tasks if there is none."""
    if task_id not in registry:
        raise KeyError(f"unknown task {task_id!r}; known tasks: {list(registry)} (register it, e.g. with adapt())")
    return registry[task_id]


def resolve_task(
    registry: Mapping[str, TaskInfo], current_task: str | None, obs_shape: tuple[int, ...], task_id: str | None
) -> TaskInfo:
    """The task an observation ``[..., n_agents, obs_dim]`` comes from: ``task_id``, else the only task of
    that shape, else ``current_task`` (``set_task``) when it has that shape."""
    if task_id is not None:
        return registered_task(registry, task_id)
    shape = tuple(obs_shape[-2:])
    matching = [i for i in registry.values() if (i.layout.n_agents, i.layout.obs_dim) == shape]
    if len(matching) == 1:
        return matching[0]
    if current_task is not None and current_task in {i.task_id for i in matching}:
        return registry[current_task]
    if not matching:
        known = {k: (i.layout.n_agents, i.layout.obs_dim) for k, i in registry.items()}
        raise ValueError(
            f"observation 'obs' has shape {tuple(obs_shape)}: expected [..., n_agents, obs_dim] of a known task "
            f"(task id -> (n_agents, obs_dim): {known})"
        )
    raise ValueError(
        f"observation shape {shape} fits several tasks {[i.task_id for i in matching]}: pass task_id= or call set_task()"
    )
