"""Run a grid of independent benchmark runs: skip finished ones, run the rest, store each result.

Backends:

- ``local`` with ``n_jobs=1``: runs one after the other in this process (easiest to debug);
- ``local`` with ``n_jobs>1``: a :class:`~concurrent.futures.ProcessPoolExecutor` (spawn
  context, one torch thread per worker, so the workers do not fight over the cores);
- ``ray``: the same runs as Ray tasks (:mod:`sb3_mattar.benchmark.ray_backend`).

Every backend ends the same way: this process writes ``<out>/runs/<run>/result.json`` from the
dictionary the run returned, so the tables built from any backend are the same.

Local runs are claimed (:mod:`sb3_mattar.benchmark.claims`), so several processes given the same
command and folder share its runs: each run is done once, a process waits for the runs that others
hold, and runs one itself if its holder ends without a result.
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import os
import threading
import time
import traceback
from collections.abc import Iterator, Sequence
from typing import Any

from tqdm.auto import tqdm

from sb3_mattar.benchmark.claims import execute_claimed
from sb3_mattar.benchmark.spec import (
    GIT_COMMIT_ENV,
    RESULT_FILE,
    RunFn,
    RunSpec,
    git_commit,
    load_finished,
    run_dir,
    write_json,
)

# seconds between looks at the runs another process holds
HELD_POLL_S = 30.0

Outcome = dict[str, Any] | BaseException | None  # a result, the run's error, or None: held by another process


class RunFailedError(RuntimeError):
    """One or more runs of a grid raised; the others were finished and stored."""


def _local_results(
    run_fn: RunFn, todo: Sequence[tuple[RunSpec, str]], n_jobs: int, force: bool
) -> Iterator[tuple[RunSpec, Outcome]]:
    # torch threads: every run's work goes through MATTAR's methods, which use the model's n_threads
    # (default 1, so n_jobs processes keep to n_jobs cores)
    if n_jobs == 1:
        for spec, folder in todo:
            try:
                yield spec, execute_claimed(run_fn, spec, folder, force)
            except Exception as error:  # keep going: one broken run must not lose the others
                yield spec, error
        return
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=n_jobs, mp_context=context) as pool:
        # each worker claims its run when it starts it, so another process can take the runs not started yet
        futures = {pool.submit(execute_claimed, run_fn, spec, folder, force): spec for spec, folder in todo}
        for future in concurrent.futures.as_completed(futures):
            error = future.exception()
            yield futures[future], (error if error is not None else future.result())


def _held_results(run_fn: RunFn, held: list[tuple[RunSpec, str]]) -> Iterator[tuple[RunSpec, Outcome]]:
    """Wait for the runs other processes hold; a run whose holder ended without a result is run here."""
    while held:
        time.sleep(HELD_POLL_S)
        waiting = []
        for spec, folder in held:
            try:
                outcome = execute_claimed(run_fn, spec, folder)
            except Exception as error:
                outcome = error
            if outcome is None:
                waiting.append((spec, folder))
            else:
                yield spec, outcome
        held = waiting


class _ProgressWatcher:
    """Shows the env steps of the running runs (their ``progress.json``) beside the grid's progress bar."""

    def __init__(self, folders: Sequence[str], bar: tqdm, interval_s: float = 5.0) -> None:
        self.folders, self.bar, self.interval_s = list(folders), bar, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            steps = total = 0
            for folder in self.folders:
                try:
                    with open(os.path.join(folder, "progress.json")) as f:
                        progress = json.load(f)
                except (OSError, ValueError):
                    continue
                steps, total = steps + progress["steps"], total + progress["total"]
            if total:
                self.bar.set_postfix_str(f"training steps of the runs started: {steps:,}/{total:,}")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _store(
    stream: Iterator[tuple[RunSpec, Outcome]],
    out_dir: str,
    results: dict[str, dict[str, Any]],
    failures: list[tuple[str, BaseException]],
    bar: tqdm,
    write: bool,
) -> list[tuple[RunSpec, str]]:
    """Keep each finished run's result (``write``: and store it), note each failure; return the runs others hold.

    Local runs store their result themselves, under their claim; Ray's workers may not share this file system.
    """
    held = []
    for spec, outcome in stream:
        if outcome is None:
            held.append((spec, run_dir(out_dir, spec)))
            bar.write(f"run {spec.name} is held by another process; waiting for its result")
            continue
        if isinstance(outcome, BaseException):
            failures.append((spec.name, outcome))
            bar.write(f"run {spec.name} failed: {outcome!r}")
        else:
            if write:
                write_json(os.path.join(run_dir(out_dir, spec), RESULT_FILE), outcome)
            results[spec.name] = outcome
        bar.update()
    return held


def run_grid(
    specs: Sequence[RunSpec],
    out_dir: str,
    run_fn: RunFn,
    n_jobs: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    force: bool = False,
    progress: bool = True,
    wait_for_held: bool = True,
) -> list[dict[str, Any]]:
    """Run every spec not finished yet and return all results, in the order of ``specs``.

    :param specs: the runs.
    :param out_dir: benchmark output folder; run ``s`` lives in ``<out>/runs/<s.name>``.
    :param run_fn: what one run does (module-level, so that worker processes can import it).
    :param n_jobs: parallel runs (local backend).
    :param backend: ``"local"`` or ``"ray"``.
    :param ray_address: Ray cluster address (None: start a local Ray).
    :param force: run again even where a finished result exists.
    :param progress: show a progress bar over the whole grid.
    :param wait_for_held: wait for the runs other processes hold; False returns without them (only the
        finished runs' results, in the order of ``specs``), e.g. to start work that needs only some of them.
    :raises RunFailedError: after all other runs finished, if any run raised.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if not isinstance(n_jobs, int) or n_jobs < 1:
        raise ValueError(f"n_jobs must be an int >= 1, got {n_jobs!r}")
    # the commit of the code this process imported, before a commit can land mid-grid; workers inherit it
    os.environ[GIT_COMMIT_ENV] = git_commit() or ""
    names = [spec.name for spec in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"two runs of the grid share a folder name: {names}")

    results: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        folder = run_dir(out_dir, spec)
        finished = None if force else load_finished(folder, spec)
        if finished is not None:
            results[spec.name] = finished
        else:
            todo.append((spec, folder))

    if backend == "ray":
        from sb3_mattar.benchmark.ray_backend import ray_results

        stream = ray_results(run_fn, todo, address=ray_address)
    else:
        stream = _local_results(run_fn, todo, n_jobs, force)

    failures: list[tuple[str, BaseException]] = []
    with tqdm(total=len(specs), initial=len(results), desc="benchmark runs", unit="run", disable=not progress) as bar:
        watcher = _ProgressWatcher([folder for _, folder in todo], bar) if progress and todo else None
        held = _store(stream, out_dir, results, failures, bar, write=backend == "ray")
        if wait_for_held:
            _store(_held_results(run_fn, held), out_dir, results, failures, bar, write=False)
        if watcher is not None:
            watcher.stop()
    if failures:
        details = "\n".join(f"- {name}:\n{''.join(traceback.format_exception(error))}" for name, error in failures)
        raise RunFailedError(f"{len(failures)} of {len(specs)} runs failed (the others are stored):\n{details}")
    return [results[spec.name] for spec in specs if spec.name in results]
