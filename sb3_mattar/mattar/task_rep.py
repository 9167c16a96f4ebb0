"""Fixed source-task representations and the result of inferring a new one."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


def orthonormal_representations(n_tasks: int, dim: int, seed: int | None = None) -> np.ndarray:
    """Draw ``n_tasks`` random vectors in R^dim and make them orthonormal (Gram-Schmidt).

    The paper fixes source representations this way so the explainer, not z, has to absorb what
    the tasks have in common, and z cannot shrink towards zero (paper Section 2.1).

    :param n_tasks: number of source tasks.
    :param dim: dimension m of a task representation; must be >= ``n_tasks``.
    :param seed: seed of the random vectors.
    :return: array ``[n_tasks, dim]`` with orthonormal rows.
    """
    if n_tasks < 1:
        raise ValueError(f"need at least one source task, got {n_tasks}")
    if dim < n_tasks:
        raise ValueError(
            f"task_rep_dim={dim} is smaller than the number of source tasks ({n_tasks}): "
            "orthogonal task representations need task_rep_dim >= number of sources"
        )
    rng = np.random.default_rng(seed)
    raw = rng.standard_normal((n_tasks, dim))
    basis: list[np.ndarray] = []
    for v in raw:
        # classical Gram-Schmidt, re-orthogonalised once for numerical safety
        for _ in range(2):
            for b in basis:
                v = v - (v @ b) * b
        basis.append(v / np.linalg.norm(v))
    return np.stack(basis).astype(np.float32)


@dataclasses.dataclass
class TaskRepresentation:
    """A task representation inferred for a (possibly unseen) task.

    :param task_id: the task it was inferred for.
    :param weights: mu, the convex weight of each source task (source id -> weight, sums to 1).
    :param z: the representation, ``sum_i mu_i z_i``.
    :param loss_curve: the inference objective per optimisation step.
    :param source_errors: forward-model prediction error on each source task's data when driven
        by this z (the paper's Figure 3a diagnostic); lower means "this task looks like that one".
    """

    task_id: str
    weights: dict[str, float]
    z: np.ndarray
    loss_curve: list[float] = dataclasses.field(default_factory=list)
    source_errors: dict[str, float] = dataclasses.field(default_factory=dict)

    def top(self, k: int = 2) -> list[tuple[str, float]]:
        """The ``k`` source tasks with the largest weights, largest first."""
        return sorted(self.weights.items(), key=lambda kv: -kv[1])[:k]

    def to_dict(self) -> dict[str, Any]:
        return {
            "task_id": self.task_id,
            "weights": dict(self.weights),
            "z": np.asarray(self.z, dtype=np.float32).tolist(),
            "loss_curve": list(self.loss_curve),
            "source_errors": dict(self.source_errors),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TaskRepresentation:
        return cls(
            task_id=data["task_id"],
            weights={k: float(v) for k, v in data["weights"].items()},
            z=np.asarray(data["z"], dtype=np.float32),
            loss_curve=[float(x) for x in data.get("loss_curve", [])],
            source_errors={k: float(v) for k, v in data.get("source_errors", {}).items()},
        )

    def __repr__(self) -> str:
        w = ", ".join(f"{k}: {v:.2f}" for k, v in self.top(len(self.weights)))
        return f"TaskRepresentation(task_id={self.task_id!r}, weights={{{w}}})"
