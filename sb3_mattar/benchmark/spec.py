"""What one benchmark run is, where it lives on disk, and how its result is stored."""

from __future__ import annotations

import dataclasses
import functools
import gc
import json
import os
import subprocess
import time
from collections.abc import Callable
from importlib import metadata
from typing import Any

RESULT_FILE = "result.json"
VERSIONED_PACKAGES = ("sb3_mattar", "torch", "stable-baselines3", "gymnasium", "pettingzoo", "numpy")


@dataclasses.dataclass
class RunSpec:
    """One independent run of the grid: (kind, family, method, seed) and its budget.

    :param kind: ``"transfer"`` (train on sources, adapt, evaluate) or ``"finetune"``.
    :param family: task family name.
    :param method: a :data:`~sb3_mattar.benchmark.profiles.METHODS` key (transfer) or a
        :data:`~sb3_mattar.benchmark.profiles.FINETUNE_VARIANTS` key (finetune).
    :param seed: random seed of the run.
    :param sources: gymnasium ids of the source tasks.
    :param unseen: gymnasium ids of the unseen tasks (finetune: the one target task).
    :param timesteps: training env steps on the sources, all of them together (SB3's ``total_timesteps``; None: no
        cap in all, each source has its ``timesteps_per_task``).
    :param adapt_steps: env steps to infer each unseen task's representation.
    :param eval_episodes: episodes per task in the final evaluation.
    :param curve_every: env steps between two learning-curve points.
    :param curve_episodes: episodes per task at each learning-curve point.
    :param finetune_steps: env steps of fine-tuning / learning from scratch (finetune only).
    :param model_kwargs: extra MATTAR constructor options.
    :param init_from: finetune only: a transfer run folder whose saved MATTAR model is reused
        instead of training a new one on the sources (None: train one).
    :param stop_when_solved: end the training on the sources early once every source's success
        rate is at least this in two learning-curve points in a row (None: train ``timesteps``).
    :param max_train_s: end the training on the sources once the policy has trained this many seconds of
        wall-clock (phase 1 and evaluations left out, resumed runs added up; None: no cap).
    :param timesteps_per_task: env steps each source task collects in all (the authors' budget: 2M per source); a
        task stops there while the others go on (None: no budget per task, ``timesteps`` alone).
    :param finetune_eps: finetune only, the ``finetune`` variant: the epsilon its exploration of the target
        starts at (then the model's linear decay to its final epsilon; MATTAR's ``finetune_initial_eps``). None:
        the model's ``exploration_initial_eps``, as for a task new to it (the runs made before the option).
        The authors' pymarl code restores the step counter with a loaded checkpoint, so their fine-tuning
        explores at the final epsilon throughout (``benchmark finetune``'s default, 0.05).
    """

    kind: str
    family: str
    method: str
    seed: int
    sources: tuple[str, ...]
    unseen: tuple[str, ...]
    timesteps: int | None
    adapt_steps: int
    eval_episodes: int
    curve_every: int
    curve_episodes: int
    finetune_steps: int = 0
    model_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    init_from: str | None = None
    stop_when_solved: float | None = None
    max_train_s: float | None = None
    finetune_eps: float | None = None
    timesteps_per_task: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("transfer", "finetune"):
            raise ValueError(f"RunSpec.kind must be 'transfer' or 'finetune', got {self.kind!r}")
        self.sources = tuple(self.sources)
        self.unseen = tuple(self.unseen)
        for name in ("seed", "timesteps", "adapt_steps", "eval_episodes", "curve_every", "curve_episodes", "finetune_steps"):
            value = getattr(self, name)
            if name == "timesteps" and value is None and self.timesteps_per_task is not None:
                continue  # no cap in all: each source's own budget ends the training
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"RunSpec.{name} must be a non-negative int, got {value!r} ({type(value).__name__})")
        per_task = self.timesteps_per_task
        if per_task is not None and (not isinstance(per_task, int) or isinstance(per_task, bool) or per_task < 1):
            raise ValueError(f"RunSpec.timesteps_per_task must be an int >= 1 or None, got {per_task!r}")
        if not self.sources:
            raise ValueError("RunSpec needs at least one source task")
        level = self.stop_when_solved
        if level is not None and (isinstance(level, bool) or not isinstance(level, int | float) or not 0 < level <= 1):
            raise ValueError(f"RunSpec.stop_when_solved must be a success rate in (0, 1] or None, got {level!r}")
        if level is not None and not self.curve_every:
            raise ValueError("RunSpec.stop_when_solved needs learning-curve points (curve_every > 0)")
        cap = self.max_train_s
        if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int | float) or not cap > 0):
            raise ValueError(f"RunSpec.max_train_s must be a number of seconds > 0 or None, got {cap!r}")
        eps = self.finetune_eps
        if eps is not None and (isinstance(eps, bool) or not isinstance(eps, int | float) or not 0 <= eps <= 1):
            raise ValueError(f"RunSpec.finetune_eps must be an epsilon in [0, 1] or None, got {eps!r}")

    @property
    def planned_timesteps(self) -> int:
        """Env steps the training on the sources is planned to take (the progress files' total): ``timesteps``, or
        the sources' own budgets together (``n_sources x timesteps_per_task``) where they are fewer. A task's last
        rollout finishes its episodes, so a run with a budget per task ends a little past it."""
        budgets = None if self.timesteps_per_task is None else self.timesteps_per_task * len(self.sources)
        return min(n for n in (self.timesteps, budgets) if n is not None)

    @property
    def name(self) -> str:
        """Folder name of the run: ``<method>_seed<k>``."""
        return f"{self.method}_seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["sources"] = list(self.sources)
        data["unseen"] = list(self.unseen)
        for key in ("stop_when_solved", "max_train_s", "finetune_eps", "timesteps_per_task"):
            if data[key] is None:
                del data[key]  # the specs of runs made before the option stay the same
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        return cls(**data)


def run_dir(out_dir: str, spec: RunSpec) -> str:
    """``<out>/runs/<method>_seed<k>``: the folder that holds one run's files."""
    return os.path.join(out_dir, "runs", spec.name)


def write_json(path: str, data: Any) -> None:
    """Write JSON atomically, so an interrupted run never leaves a half-written result."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def load_finished(path: str, spec: RunSpec) -> dict[str, Any] | None:
    """The stored result of ``spec`` in run folder ``path`` if it finished, else None.

    :raises ValueError: if the folder holds a finished run of a different configuration (a
        table must never mix budgets); use another ``--out`` or ``--force``.
    """
    file = os.path.join(path, RESULT_FILE)
    if not os.path.exists(file):
        return None
    try:
        with open(file) as f:
            result = json.load(f)
    except json.JSONDecodeError:
        return None  # a torn file from a crash: run again
    if not result.get("complete"):
        return None
    if result.get("spec") != spec.to_dict():
        stored = result.get("spec", {})
        diff = {k: (stored.get(k), v) for k, v in spec.to_dict().items() if stored.get(k) != v}
        raise ValueError(
            f"{file} holds a finished run of another configuration (stored, requested): {diff}; "
            "use another --out, or --force to run it again"
        )
    return result


def package_versions() -> dict[str, str]:
    """Versions of the packages a result depends on (``"missing"`` where not installed)."""
    versions = {}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "missing"
    return versions


# the grid process's commit, for its worker processes (empty: not a git checkout)
GIT_COMMIT_ENV = "SB3_MATTAR_GIT_COMMIT"


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The git commit of the sb3_mattar checkout this process imported, or None outside a git checkout.

    Read once per process, at the first call (the benchmark makes it when a grid starts): a commit made while a
    long grid runs must not be recorded for code the process imported before it. ``-dirty`` is appended when
    tracked files differed from that commit. A worker process of a grid (``n_jobs > 1``) takes the grid
    process's commit from ``$SB3_MATTAR_GIT_COMMIT``, set by :func:`~sb3_mattar.benchmark.runner.run_grid`:
    a worker spawned later must not read a commit made since.
    """
    inherited = os.environ.get(GIT_COMMIT_ENV)
    if inherited is not None:
        return inherited or None
    here = os.path.dirname(os.path.abspath(__file__))

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10, check=True).stdout

    try:
        commit = git("rev-parse", "HEAD").strip()
        dirty = bool(git("status", "--porcelain", "--untracked-files=no").strip())
    except (OSError, subprocess.SubprocessError):
        return None
    return (commit + "-dirty" if dirty else commit) or None


# A run function: does one run, may write files (a saved model) into the folder it is given,
# and returns the run's raw figures as a JSON-serialisable dict.
RunFn = Callable[[RunSpec, str], dict[str, Any]]


def execute(run_fn: RunFn, spec: RunSpec, folder: str) -> dict[str, Any]:
    """Do one run and wrap its figures with what makes them reproducible.

    :param run_fn: the run function.
    :param spec: the run.
    :param folder: where the run may write its files.
    :return: the full result: ``spec``, ``figures`` (what ``run_fn`` returned), package
        versions, git commit, wall time and ``complete=True``.
    """
    os.makedirs(folder, exist_ok=True)
    start = time.perf_counter()
    try:
        figures = run_fn(spec, folder)
    finally:
        # A model holds reference cycles, so it outlives the run until the cyclic collector runs, and in a
        # long process full of long-lived objects that can take many runs: SMAX runs one after the other
        # held 17 GB of finished runs' buffers. Collect now, so the next run starts with the memory free.
        gc.collect()
    return {
        "complete": True,
        "spec": spec.to_dict(),
        "figures": figures,
        "versions": package_versions(),
        "git_commit": git_commit(),
        "wall_time_s": time.perf_counter() - start,
    }
