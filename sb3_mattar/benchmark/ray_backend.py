"""Ray backend: the same runs as Ray tasks, on a local Ray or on a cluster (``--ray-address``).

Ray is an optional extra (``pip install ray``) and is imported only here, only when asked for.
A task runs in a scratch folder on whichever node Ray picks and returns its result together with
the files it wrote; this process stores both in ``<out>/runs/<run>/``, exactly where the local
backend stores them. So a cluster needs no shared file system, and tables built from either
backend are the same. The nodes need sb3_mattar installed (or a Ray ``runtime_env`` that ships it).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Sequence
from typing import Any

from sb3_mattar.benchmark.spec import RunSpec, execute


def import_ray() -> Any:
    """Import Ray, or explain how to install it."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            "--backend ray needs the optional dependency 'ray', which is not installed: pip install ray"
        ) from error
    return ray


def _run_in_scratch(run_fn: Any, spec: RunSpec) -> tuple[dict[str, Any], dict[str, bytes]]:
    # Runs on a Ray worker; Ray gives each task one CPU, and MATTAR works with its n_threads (default 1).
    with tempfile.TemporaryDirectory(prefix=f"sb3_mattar_{spec.name}_") as scratch:
        result = execute(run_fn, spec, scratch)
        files = {}
        for root, _, names in os.walk(scratch):
            for name in names:
                path = os.path.join(root, name)
                with open(path, "rb") as f:
                    files[os.path.relpath(path, scratch)] = f.read()
    return result, files


def _store_files(folder: str, files: dict[str, bytes]) -> None:
    for relpath, data in files.items():
        path = os.path.join(folder, relpath)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "wb") as f:
            f.write(data)


def ray_results(
    run_fn: Any, todo: Sequence[tuple[RunSpec, str]], address: str | None = None
) -> Iterator[tuple[RunSpec, dict[str, Any] | BaseException]]:
    """Submit every run as a Ray task; yield ``(spec, result or exception)`` as each one ends.

    :param run_fn: the run function (see :data:`sb3_mattar.benchmark.runner.RunFn`).
    :param todo: ``(spec, folder)`` of each run to do; each run's files land in its folder.
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``...); None starts a
        local Ray for this call and shuts it down afterwards.
    """
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_run_in_scratch)
        pending = {task.remote(run_fn, spec): (spec, folder) for spec, folder in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            spec, folder = pending.pop(ready[0])
            try:
                result, files = ray.get(ready[0])
            except Exception as error:  # a failed task must not lose the others
                yield spec, error
                continue
            _store_files(folder, files)
            yield spec, result
    finally:
        if started_here:
            ray.shutdown()
