"""Helpers shared by the benchmark scripts (imported as a sibling module: run the scripts from any folder)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np


class RandomValid:
    """Uniform random available actions: argmax of pre-drawn uniforms over the mask.

    :param shape: shape of one action mask (e.g. ``(n_envs, n_agents, n_actions)``).
    :param seed: seed of the pre-drawn noise.
    :param pool: how many noise arrays to cycle through.
    """

    def __init__(self, shape: tuple[int, ...], seed: int = 0, pool: int = 1024) -> None:
        self.noise = np.random.default_rng(seed).random((pool, *shape)) + 1e-3
        self.i = 0

    def __call__(self, mask: np.ndarray) -> np.ndarray:
        self.i = (self.i + 1) % len(self.noise)
        return (mask * self.noise[self.i].reshape(mask.shape)).argmax(-1)


def timed(step: Callable[[], int], seconds: float, warmup: int = 20, inner: int = 20) -> float:
    """Call ``step`` (returns env-steps done) until ``seconds`` have passed; return env-steps/s.

    :param warmup: calls before timing starts.
    :param inner: calls between two clock reads (fewer clock reads for fast steps).
    """
    for _ in range(warmup):
        step()
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(inner):
            steps += step()
    return steps / elapsed


def save_json(payload: Any, path: str) -> None:
    """Write ``payload`` to ``path`` (creating its folder) and say where."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(payload, f, indent=2)
    print(f"saved {path}")
