"""Benchmark profiles (budgets), task families and the compared methods.

A *profile* fixes the budget of one benchmark: seeds, training steps, adaptation steps, episodes
per evaluation, how often learning curves are sampled, and small MATTAR overrides that keep the
cheap profiles cheap. Every explicit command-line flag overrides its profile's value, and the
resolved values are written into every output, so a table always says what produced it.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from sb3_mattar.envs.smax import SMAX_MARINE_SOURCES, SMAX_MARINE_UNSEEN, SMAX_SZ_SOURCES, SMAX_SZ_UNSEEN

# ---------------------------------------------------------------------------------------------
# Methods: MATTAR and the paper's two ablations (Section 4.1)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Method:
    """One row of the transfer table.

    :param key: short name used in folders and on the command line.
    :param label: the paper's row label.
    :param kwargs: MATTAR constructor options that define the method.
    :param adapts: whether an unseen task's representation is inferred before evaluating it.
    """

    key: str
    label: str
    kwargs: dict[str, Any]
    adapts: bool


METHODS: dict[str, Method] = {
    m.key: m
    for m in (
        Method("mattar", "MATTAR", {"use_task_rep": True, "task_rep": "learned"}, adapts=True),
        # The paper trains the same MATTAR model and feeds z = 0 at transfer.
        Method("no_task_rep", "w/o task rep.", {"use_task_rep": False}, adapts=False),
        Method("zero_task_rep", "0 task rep.", {"use_task_rep": True, "task_rep": "zero"}, adapts=True),
    )
}

# Fine-tuning comparison (paper Section 4.2, Figure 4).
FINETUNE_VARIANTS: dict[str, str] = {
    "finetune": "MATTAR fine-tuning",
    "scratch_no_rep": "Learn from scratch w/o repr.",
    "scratch_rep": "Learn from scratch w/ repr.",
}

# ---------------------------------------------------------------------------------------------
# Task families
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Family:
    """A task family: how a task name becomes a gymnasium id, and the paper's default tasks.

    :param name: family name on the command line.
    :param id_format: gymnasium id with ``{}`` where the task name goes.
    :param sources: default source task names.
    :param unseen: default unseen task names.
    """

    name: str
    id_format: str
    sources: tuple[str, ...]
    unseen: tuple[str, ...]

    def env_id(self, task: str | int) -> str:
        """Gymnasium id of one task; a full id (containing ``/``) passes through unchanged."""
        task = str(task)
        return task if "/" in task else self.id_format.format(task)


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("spread", "mattar/Spread-{}-v0", ("2", "4", "7", "9"), ("3", "5", "6", "8")),
        Family("gather", "mattar/Gather-{}-v0", ("2", "4", "7", "9"), ("3", "5", "10", "15")),
        # The case study: eight source goals; unseen goal "unseen-k" lies between source goals k
        # (nearest) and k+1 (second nearest), as the paper's unseen goal lies near its task-4 and task-3.
        # All eight unseen goals: one goal's zero-shot success is 0 or 1 per seed (the episode is
        # deterministic), so it says little about a method on its own.
        Family(
            "navigation", "mattar/Navigation-{}-v0", tuple(str(k) for k in range(8)), tuple(f"unseen-{k}" for k in range(8))
        ),
        # the paper's SMAC series on JaxMARL's SMAX (Tables 3 and 1; the smax extra)
        Family("smax-marines", "mattar/SMAX-{}-v0", SMAX_MARINE_SOURCES, SMAX_MARINE_UNSEEN),
        Family("smax-sz", "mattar/SMAX-{}-v0", SMAX_SZ_SOURCES, SMAX_SZ_UNSEEN),
    )
}


def task_size(env_id: str) -> int | None:
    """Number of agents encoded in a grid-MPE id (``mattar/Spread-5-v0`` -> 5), else None."""
    match = re.fullmatch(r"mattar/(?:Spread|Gather)-(\d+)-v\d+", env_id)
    return int(match.group(1)) if match else None


def task_label(env_id: str) -> str:
    """Short column label of a task: ``mattar/Spread-5-v0`` -> ``5``, ``mattar/SMAX-5m_vs_6m-v0`` -> ``5m_vs_6m``."""
    match = re.fullmatch(r"mattar/[A-Za-z]+-(.+)-v\d+", env_id)
    return match.group(1) if match else env_id


def paper_key(env_id: str) -> int | str:
    """The paper's column of a task: its number of agents for grid MPE (``5``), else its label (a SMAX map name)."""
    size = task_size(env_id)
    return size if size is not None else task_label(env_id)


# Spread's own settings: gamma 0.95 and lr 1e-3 learnt Spread-4 about twice as well per step as pymarl's 0.99
# and 5e-4 (the library's defaults, which Gather, Navigation and the rendezvous test learn at), and a batch
# capped at 128 agent-episodes keeps a Spread-9 update near a Spread-4 one (docs/results.md, "Learning the
# sources"; the quick profile before and after: "Rerun on today's code").
SPREAD_KWARGS: dict[str, Any] = {"gamma": 0.95, "learning_rate": 1e-3, "batch_agents": 128, "gradient_steps": 1}

# Presets: a learner as someone else ran it, over any profile (``--preset``), on top of the profile's and the
# family's settings and under the command's own ``--model-kwargs``.
PRESETS: dict[str, dict[str, Any]] = {
    # the authors' learner (LAMDA-RL/MATTAR's pymarl config and multi-task loop): RMSprop 5e-4 (alpha 0.99, eps
    # 1e-5), gradient clip 10, gamma 0.99, 1-step double-Q targets, 32 episodes per batch for every task; each
    # round visits the tasks in a new random order, 12 episodes then 12 updates of that task only; a target sync
    # every 200 episodes over all tasks; epsilon 1 -> 0.05 over 50k steps; the limit step stored as terminal
    "authors": {
        "learning_rate": 5e-4,
        # their agent: one attention per entity type, z read at its last layer only
        "policy_kwargs": {
            "optimizer_class": "torch.optim.rmsprop:RMSprop",
            "z_input": "last_layer",
            "attention_per_type": True,
        },
        "max_grad_norm": 10.0,
        "gamma": 0.99,
        "td_lambda": 0.0,
        "batch_size": 32,
        "batch_agents": None,
        "buffer_size": 5000,
        "n_envs": 12,
        "gradient_steps": 1,
        "update_unit": "episode",
        "update_schedule": "per_task",
        "task_order": "shuffled",
        "target_update_interval": 200,
        "target_update_schedule": "global",
        "exploration_steps": 50_000,
        "timeout_as_terminal": True,
    },
}


def get_preset(name: str) -> dict[str, Any]:
    """A preset's MATTAR options by name (ValueError naming the presets for an unknown one)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {sorted(PRESETS)}")
    return PRESETS[name]

# ---------------------------------------------------------------------------------------------
# Profiles
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Profile:
    """The budget of one benchmark.

    :param name: profile name.
    :param seeds: number of seeds (seeds ``0 .. seeds-1``).
    :param timesteps: training env steps on the source tasks per run, all of them together (None: no cap in all,
        each source has ``timesteps_per_task``).
    :param timesteps_per_task: env steps each source task collects per run, as in the authors' multi-task loop
        (None: ``timesteps`` alone).
    :param adapt_steps: env steps collected to infer each unseen task's representation.
    :param eval_episodes: episodes per task in the final zero-shot evaluation.
    :param curve_every: env steps between two learning-curve points.
    :param curve_episodes: episodes per source task at each learning-curve point.
    :param finetune_steps: env steps of each fine-tuning / from-scratch run.
    :param methods: keys of :data:`METHODS` to run.
    :param max_sources: keep only the first ``max_sources`` default source tasks (None: all).
    :param max_unseen: keep only the first ``max_unseen`` default unseen tasks (None: all).
    :param model_kwargs: MATTAR constructor overrides (e.g. a shorter phase 1 for cheap profiles).
    :param family_kwargs: family name -> MATTAR constructor overrides for that family only, applied on
        top of ``model_kwargs`` (e.g. what a family's larger episodes need to fit this machine's RAM).
    :param exploration_fraction: when set and ``model_kwargs`` gives no ``exploration_steps``, epsilon
        anneals over this fraction of each source task's own steps (MATTAR anneals per task):
        ``timesteps_per_task``, or the task's share ``timesteps / n_sources`` without one. A fixed step count
        would leave epsilon high on a family with many sources sharing a budget in all (eight Navigation goals).
    :param note: one sentence printed with every table made under this profile.
    """

    name: str
    seeds: int
    timesteps: int | None
    adapt_steps: int
    eval_episodes: int
    curve_every: int
    curve_episodes: int
    finetune_steps: int
    timesteps_per_task: int | None = None
    methods: tuple[str, ...] = tuple(METHODS)
    max_sources: int | None = None
    max_unseen: int | None = None
    model_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    family_kwargs: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    exploration_fraction: float | None = None
    note: str = ""

    def __post_init__(self) -> None:
        if self.timesteps is None and self.timesteps_per_task is None:
            raise ValueError(f"profile {self.name!r} needs a budget: timesteps, timesteps_per_task or both")

    def exploration_steps(self, timesteps: int | None, n_sources: int, timesteps_per_task: int | None = None) -> int | None:
        """Epsilon's decay length per task for a run of ``timesteps`` in all (or ``timesteps_per_task`` each) on
        ``n_sources`` tasks (None: no fraction; an ``exploration_steps`` in the resolved ``model_kwargs`` wins,
        see ``resolve_config``)."""
        if self.exploration_fraction is None:
            return None
        per_task = timesteps_per_task if timesteps_per_task is not None else (timesteps or 0) / max(1, n_sources)
        return max(1, round(self.exploration_fraction * per_task))


PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
        Profile(
            name="tiny",
            seeds=1,
            timesteps=2_000,
            adapt_steps=500,
            eval_episodes=4,
            curve_every=1_000,
            curve_episodes=2,
            finetune_steps=1_000,
            max_sources=2,
            max_unseen=1,
            # a small phase 1, small batches and buffers: seconds per run, not minutes
            model_kwargs={
                "n_envs": 4,
                "batch_size": 8,
                "buffer_size": 200,
                "exploration_steps": 1_000,
                "phase1_kwargs": {"steps": 500, "updates": 50, "batch_size": 64},
                "transfer_kwargs": {"updates": 30},
                "target_update_interval": 20,
            },
            note="tiny: a smoke test (CI); its figures mean nothing.",
        ),
        Profile(
            name="quick",
            seeds=2,
            timesteps=100_000,
            adapt_steps=5_000,
            eval_episodes=32,
            curve_every=20_000,
            curve_episodes=8,
            finetune_steps=50_000,
            # batches a quarter of the library's: an update of 8 episodes per task costs about a quarter of
            # one of 32, an explainer update of 64 transitions per source a third of one of 256
            # (benchmarks/train_throughput.py, benchmarks/phase1_speed.py)
            model_kwargs={
                "batch_size": 8,
                "phase1_kwargs": {"steps": 5_000, "updates": 300, "batch_size": 64},
            },
            # epsilon anneals over each task's own steps: a fifth of a task's share (Spread 5k, Navigation
            # 2.5k); a fixed 20k would leave epsilon near 0.4 on eight Navigation goals (12.5k steps each).
            exploration_fraction=0.2,
            family_kwargs={"spread": SPREAD_KWARGS},
            note=(
                "quick: 2 seeds, 100k training steps in all, 5k adaptation steps, batches of 8 episodes per task, "
                "phase 1 on 5k samples per source with 300 explainer updates of 64 (the paper: 5 seeds, 2M steps per source "
                "task, 50k adaptation steps, 32 episodes, 50k samples); sized for one family in about 40 min on an idle "
                "2-core CPU with --n-jobs 2. Not the paper's budget."
            ),
        ),
        Profile(
            name="paper",
            seeds=5,
            # the authors' budget: 2M env steps for each source task (their runner's t_max per task), no cap in all
            timesteps=None,
            timesteps_per_task=2_000_000,
            adapt_steps=50_000,
            eval_episodes=32,
            curve_every=50_000,
            curve_episodes=16,
            finetune_steps=2_000_000,
            # a quarter of the authors' updates per episode: with four sources sharing 2M steps one update per
            # episode was ~4 h per run here, a quarter fit 90 min, and per wall-clock second it learnt more
            # (docs/results.md, "Learning the sources"); the library default stays the authors' 1
            # epsilon anneals over the authors' epsilon_anneal_time, 50k env steps on each task (the library's default)
            model_kwargs={"gradient_steps": 0.25, "exploration_steps": 50_000},
            family_kwargs={
                # with Spread's own settings one update per episode (SPREAD_KWARGS) learnt Spread-4 more per
                # wall-clock second than a quarter, under a 90-minute cap per run (docs/results.md, "The
                # four-source run with `learning_rate=1e-3` and `gamma=0.95`")
                "spread": SPREAD_KWARGS,
                # SMAX episodes are large (1.4 MB per 10m_vs_11m episode as float32): the authors' 5000 episodes
                # per source would hold ~15 GB on the marine sources; float16 storage halves it, so two runs
                # fit 24 GB (observations and states are unit-scale features, exact enough in float16)
                "smax-marines": {"obs_dtype": "float16"},
                "smax-sz": {"obs_dtype": "float16"},
            },
            note=(
                "paper: the paper's budget (2M env steps per source task, 5 seeds, 50k adaptation steps, 32 episodes), "
                "with 0.25 updates per collected episode (the authors': 1) except on Spread (1)."
            ),
        ),
    )
}


def get_profile(name: str) -> Profile:
    """The profile called ``name``, with a clear error for an unknown one."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}: expected one of {sorted(PROFILES)}")
    return PROFILES[name]


def get_family(name: str) -> Family:
    """The task family called ``name``, with a clear error for an unknown one."""
    if name not in FAMILIES:
        raise ValueError(f"unknown task family {name!r}: expected one of {sorted(FAMILIES)}")
    return FAMILIES[name]


def get_method(key: str) -> Method:
    """The method called ``key`` (a key or the paper's label), with a clear error for an unknown one."""
    for method in METHODS.values():
        if key in (method.key, method.label):
            return method
    raise ValueError(f"unknown method {key!r}: expected one of {sorted(METHODS)}")
