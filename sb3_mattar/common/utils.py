"""How the library's work runs: its own torch thread count, and glibc's allocator kept from returning memory."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import torch as th

# -- torch threads ---------------------------------------------------------------------------------
F = TypeVar("F", bound=Callable[..., Any])


def check_n_threads(n_threads: Any) -> int | None:
    """``n_threads`` if it is None or a whole number >= 1, else a ValueError that names the allowed values."""
    if n_threads is None:
        return None
    if isinstance(n_threads, bool) or not isinstance(n_threads, int) or n_threads < 1:
        raise ValueError(f"n_threads must be None (leave torch's setting alone) or an int >= 1, got {n_threads!r}")
    return n_threads


@contextlib.contextmanager
def torch_threads(n_threads: int | None) -> Iterator[None]:
    """Run a block with ``n_threads`` torch intra-op threads, then restore the caller's setting.

    ``None`` leaves torch's setting alone. The library's networks are small: on a small or shared
    CPU one thread is much faster than torch's default of one per core (``benchmarks/threads.py``),
    while the caller's own torch code keeps whatever it asked for.
    """
    if n_threads is None:
        yield
        return
    previous = th.get_num_threads()
    if previous == n_threads:
        yield
        return
    th.set_num_threads(n_threads)
    try:
        yield
    finally:
        th.set_num_threads(previous)


def with_torch_threads(method: F) -> F:
    """Decorate a method so it runs under ``torch_threads(self.n_threads)`` (see :func:`torch_threads`),
    after :func:`tune_malloc`."""

    @functools.wraps(method)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        tune_malloc()
        with torch_threads(getattr(self, "n_threads", None)):
            return method(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]


# -- the allocator ----------------------------------------------------------------------------------
# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MALLOPT_SETTINGS = ((_M_MMAP_THRESHOLD, 1 << 30), (_M_TOP_PAD, 512 << 20), (_M_TRIM_THRESHOLD, 1 << 30))
_malloc_tuned: bool | None = None


def tune_malloc() -> bool:
    """Keep the large blocks of a training update in glibc's heap for reuse (once per process).

    An update on a big team creates tensors of tens of MB. By default glibc serves each from a fresh
    ``mmap`` (its pages fault in on first touch) and trims freed memory back to the OS. With a 1 GiB
    mmap threshold, a 512 MiB top pad and a 1 GiB trim threshold a Spread-9 update ran 1.39x faster
    (1251 -> 903 ms; Spread-4: no change) with the same parameters after it, for 24% more peak memory
    (``benchmarks/malloc.py``, ``benchmarks/results/malloc.json``): freed memory stays with the process.

    Does nothing off glibc or with the environment variable ``SB3_MATTAR_MALLOPT=0``.

    :return: whether the settings are in place.
    """
    global _malloc_tuned
    if _malloc_tuned is None:
        _malloc_tuned = False
        name = ctypes.util.find_library("c")
        if os.environ.get("SB3_MATTAR_MALLOPT", "1") != "0" and name is not None:
            try:
                mallopt = ctypes.CDLL(name).mallopt
            except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to tune
                mallopt = None
            if mallopt is not None:
                _malloc_tuned = all(mallopt(param, value) == 1 for param, value in _MALLOPT_SETTINGS)
    return _malloc_tuned


def moved_attribute(module: str, name: str, moved: dict[str, str]) -> Any:
    """A module-level ``__getattr__``'s answer for a name that moved: a DeprecationWarning, then the object.

    :param module: the old module's name.
    :param name: the name asked for.
    :param moved: old name -> ``"new.module:new_name"``.
    :raise AttributeError: for a name that is not in ``moved``.
    """
    if name not in moved:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    import importlib
    import warnings

    target, new_name = moved[name].split(":")
    warnings.warn(
        f"{module}.{name} moved to {target}.{new_name}; the old name goes in the next release",
        DeprecationWarning,
        stacklevel=3,
    )
    return getattr(importlib.import_module(target), new_name)


# deprecated aliases: the task helpers moved to sb3_mattar.common.tasks (`task_layout` is `get_layout`)
_MOVED = {
    old: f"sb3_mattar.common.tasks:{new}"
    for old, new in {
        "make_task_vec_env": "make_task_vec_env",
        "check_team_spaces": "check_team_spaces",
        "task_episode_limit": "task_episode_limit",
        "task_id_of": "task_id_of",
        "task_layout": "get_layout",
        "TEAM_OBS_KEYS": "TEAM_OBS_KEYS",
    }.items()
}


def __getattr__(name: str) -> Any:
    return moved_attribute(__name__, name, _MOVED)
