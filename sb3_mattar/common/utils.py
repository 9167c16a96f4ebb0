"""How the library's work runs: its own torch thread count, with the caller's setting restored afterwards."""

from __future__ import annotations

import contextlib
import functools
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
    """Decorate a method so it runs under ``torch_threads(self.n_threads)`` (see :func:`torch_threads`)."""

    @functools.wraps(method)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        with torch_threads(getattr(self, "n_threads", None)):
            return method(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]
