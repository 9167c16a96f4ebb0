"""Kept for old imports: the batched core contract lives in :mod:`sb3_mattar.common.batched` (the ground layer)."""

from sb3_mattar.common.batched import BatchedParallelEnv, BatchedTaskCore

__all__ = ["BatchedParallelEnv", "BatchedTaskCore"]
