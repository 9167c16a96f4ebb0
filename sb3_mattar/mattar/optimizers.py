"""One optimizer state per training task (``optimizer_state="per_task"``).

With ``update_schedule="per_task"`` the updates come in blocks: ``n_envs`` episodes of one task, then
``n_envs`` updates on that task's batches, then the next task. A shared Adam carries the previous
task's first moment (beta1 0.9: a half-life of about 7 updates) into most of the next block, so a
block of 8 follows the last task's gradient as much as its own. With one state per task each task's
updates use the moments of its own gradients; the parameters stay shared, and so does every
network: what the policy can represent does not change.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import torch as th


class TaskOptimizers:
    """Task id -> an optimizer over the same (shared) parameters, made on first use.

    Saved and loaded with the model like ``policy.optimizer`` (:meth:`state_dict` /
    :meth:`load_state_dict`: plain tensors and numbers, read with ``weights_only=True``).

    :param make: builds a new optimizer over the policy's trainable parameters.
    """

    def __init__(self, make: Callable[[], th.optim.Optimizer]) -> None:
        self._make = make
        self._by_task: dict[str, th.optim.Optimizer] = {}

    def get(self, task_id: str) -> th.optim.Optimizer:
        """The optimizer of ``task_id`` (a new one on the task's first update)."""
        if task_id not in self._by_task:
            self._by_task[task_id] = self._make()
        return self._by_task[task_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self._by_task)

    def __len__(self) -> int:
        return len(self._by_task)

    def state_dict(self) -> dict[str, Any]:
        return {task_id: optimizer.state_dict() for task_id, optimizer in self._by_task.items()}

    def load_state_dict(self, state: dict[str, Any], strict: bool = True) -> None:
        """Restore every task's state (``strict`` is SB3's ``set_parameters`` argument: task states are always exact)."""
        if not isinstance(state, dict):
            raise ValueError(f"task optimizer states must be a dict of task id -> optimizer state, got {type(state).__name__}")
        self._by_task = {}
        for task_id, optimizer_state in state.items():
            self.get(task_id).load_state_dict(optimizer_state)
