"""The paper's published figures, shown beside ours in every table (paper Tables 1 and 3-6, Section 3).

Cells are ``(mean, std)`` success (win) rates over the paper's five seeds. Keys are the paper's
column headers: the task's size (number of agents) for MPE, the map name for SMAC (written out in
full: the paper's ``5m_6m`` is ``5m_vs_6m``). The SMAC figures are StarCraft II's: our ``smax-*``
families run JaxMARL's SMAX, whose heuristic enemy and unit stats differ, so their ``/ paper``
cells are a reference, not a target (see :data:`PAPER_SOURCES`).
"""

from __future__ import annotations

# Table 4: Spread (discrete MPE), rows MATTAR and the two ablations.
# Table 5: Gather (discrete MPE).
# Table 1: SMAC's stalker/zealot series; Table 3: SMAC's marine series (StarCraft II, not SMAX).
PAPER_TRANSFER: dict[str, dict[str, dict[int | str, tuple[float, float]]]] = {
    "spread": {
        "MATTAR": {
            2: (1.00, 0.00), 4: (0.97, 0.03), 7: (0.17, 0.16), 9: (0.12, 0.05),
            3: (0.98, 0.01), 5: (0.75, 0.12), 6: (0.19, 0.10), 8: (0.09, 0.09),
        },
        "w/o task rep.": {
            2: (1.00, 0.00), 4: (0.55, 0.30), 7: (0.02, 0.01), 9: (0.00, 0.00),
            3: (0.83, 0.13), 5: (0.30, 0.13), 6: (0.03, 0.04), 8: (0.00, 0.00),
        },
        "0 task rep.": {
            2: (0.98, 0.01), 4: (0.96, 0.03), 7: (0.13, 0.18), 9: (0.09, 0.04),
            3: (0.94, 0.07), 5: (0.70, 0.17), 6: (0.09, 0.09), 8: (0.09, 0.07),
        },
    },
    "gather": {
        "MATTAR": {
            2: (1.00, 0.00), 4: (1.00, 0.00), 7: (0.82, 0.11), 9: (0.84, 0.17),
            3: (1.00, 0.00), 5: (1.00, 0.00), 10: (0.63, 0.12), 15: (0.55, 0.22),
        },
        "w/o task rep.": {
            2: (1.00, 0.00), 4: (1.00, 0.00), 7: (0.88, 0.09), 9: (0.84, 0.17),
            3: (1.00, 0.00), 5: (0.99, 0.01), 10: (0.62, 0.13), 15: (0.53, 0.18),
        },
        "0 task rep.": {
            2: (1.00, 0.00), 4: (1.00, 0.00), 7: (0.73, 0.26), 9: (0.75, 0.18),
            3: (1.00, 0.00), 5: (0.99, 0.01), 10: (0.54, 0.26), 15: (0.50, 0.29),
        },
    },
    "smax-sz": {
        "MATTAR": {
            "2s3z": (1.00, 0.00), "3s5z": (0.99, 0.01), "3s5z_vs_3s6z": (0.48, 0.13),
            "1s8z": (0.79, 0.09), "1s9z": (0.60, 0.12), "2s8z": (0.93, 0.09), "2s9z": (0.84, 0.04), "7s3z": (0.16, 0.12),
        },
        "w/o task rep.": {
            "2s3z": (0.99, 0.01), "3s5z": (0.96, 0.02), "3s5z_vs_3s6z": (0.20, 0.08),
            "1s8z": (0.12, 0.13), "1s9z": (0.07, 0.12), "2s8z": (0.47, 0.18), "2s9z": (0.25, 0.20), "7s3z": (0.15, 0.19),
        },
        "0 task rep.": {
            "2s3z": (0.23, 0.12), "3s5z": (0.08, 0.05), "3s5z_vs_3s6z": (0.00, 0.00),
            "1s8z": (0.02, 0.03), "1s9z": (0.00, 0.00), "2s8z": (0.01, 0.01), "2s9z": (0.02, 0.02), "7s3z": (0.00, 0.00),
        },
    },
    "smax-marines": {
        "MATTAR": {
            "5m": (1.00, 0.00), "5m_vs_6m": (0.72, 0.05), "8m_vs_9m": (0.83, 0.05), "10m_vs_11m": (0.81, 0.09),
            "3m": (0.94, 0.27), "4m": (0.97, 0.02), "4m_vs_5m": (0.04, 0.05), "6m": (1.00, 0.00),
            "6m_vs_7m": (0.74, 0.15), "7m": (1.00, 0.00), "7m_vs_8m": (0.83, 0.04), "8m": (1.00, 0.00),
            "9m": (1.00, 0.00), "9m_vs_10m": (0.84, 0.09), "10m": (1.00, 0.00), "10m_vs_12m": (0.07, 0.01),
        },
        "w/o task rep.": {
            "5m": (0.97, 0.01), "5m_vs_6m": (0.01, 0.02), "8m_vs_9m": (0.01, 0.01), "10m_vs_11m": (0.01, 0.03),
            "3m": (0.86, 0.03), "4m": (0.88, 0.04), "4m_vs_5m": (0.00, 0.00), "6m": (0.95, 0.03),
            "6m_vs_7m": (0.03, 0.02), "7m": (0.94, 0.03), "7m_vs_8m": (0.08, 0.10), "8m": (0.93, 0.04),
            "9m": (0.86, 0.05), "9m_vs_10m": (0.04, 0.02), "10m": (0.52, 0.22), "10m_vs_12m": (0.00, 0.00),
        },
        "0 task rep.": {
            "5m": (0.78, 0.39), "5m_vs_6m": (0.16, 0.12), "8m_vs_9m": (0.30, 0.24), "10m_vs_11m": (0.40, 0.28),
            "3m": (0.00, 0.00), "4m": (0.21, 0.15), "4m_vs_5m": (0.01, 0.01), "6m": (0.67, 0.47),
            "6m_vs_7m": (0.31, 0.22), "7m": (0.67, 0.47), "7m_vs_8m": (0.49, 0.35), "8m": (0.67, 0.47),
            "9m": (0.66, 0.46), "9m_vs_10m": (0.32, 0.24), "10m": (0.65, 0.46), "10m_vs_12m": (0.00, 0.00),
        },
    },
}  # fmt: skip

# Where each family's "/ paper" figures come from, printed under its table.
PAPER_SOURCES: dict[str, str] = {
    "spread": "paper Table 4 (Spread, discrete MPE)",
    "gather": "paper Table 5 (Gather, discrete MPE)",
    "smax-sz": (
        "paper Table 1 (SMAC's stalker/zealot series), win rates in StarCraft II, not SMAX: JaxMARL's SMAX has its own "
        "heuristic enemy and unit stats, so only the comparison of the rows (MATTAR against its ablations) carries over"
    ),
    "smax-marines": (
        "paper Table 3 (SMAC's marine series), win rates in StarCraft II, not SMAX: JaxMARL's SMAX has its own "
        "heuristic enemy and unit stats, so only the comparison of the rows (MATTAR against its ablations) carries over"
    ),
}

# Table 6 (SMAC part; the MMM columns need medivacs, which SMAX lacks): mu of two unseen tasks per
# series, unseen map -> source map -> coefficient. Section 4.1: 5m takes 61% on 4m; on 10m_vs_12m,
# 5m and 10m_vs_11m take equal shares, 86% together. StarCraft II figures, as above.
PAPER_WEIGHTS: dict[str, dict[str, dict[str, float]]] = {
    "smax-marines": {
        "4m": {"5m": 0.61, "5m_vs_6m": 0.13, "8m_vs_9m": 0.14, "10m_vs_11m": 0.12},
        "10m_vs_12m": {"5m": 0.43, "5m_vs_6m": 0.07, "8m_vs_9m": 0.08, "10m_vs_11m": 0.43},
    },
    "smax-sz": {
        "3s4z": {"2s3z": 0.21, "3s5z": 0.59, "3s5z_vs_3s6z": 0.21},
        "3s5z_vs_3s7z": {"2s3z": 0.18, "3s5z": 0.21, "3s5z_vs_3s6z": 0.61},
    },
}

# The paper's source and unseen tasks of each family (Tables 4 and 5; Tables 1 and 3).
PAPER_TASKS: dict[str, tuple[tuple[int | str, ...], tuple[int | str, ...]]] = {
    "spread": ((2, 4, 7, 9), (3, 5, 6, 8)),
    "gather": ((2, 4, 7, 9), (3, 5, 10, 15)),
    "smax-sz": (("2s3z", "3s5z", "3s5z_vs_3s6z"), ("1s8z", "1s9z", "2s8z", "2s9z", "7s3z")),
    "smax-marines": (
        ("5m", "5m_vs_6m", "8m_vs_9m", "10m_vs_11m"),
        ("3m", "4m", "4m_vs_5m", "6m", "6m_vs_7m", "7m", "7m_vs_8m", "8m", "9m", "9m_vs_10m", "10m", "10m_vs_12m"),
    ),
}

# Section 3 / Figure 3a: on the case study's unseen goal the two largest weights are on the
# two nearest source goals, "task-4" and "task-3", approximately 0.7 and 0.3, and the forward
# model driven by the inferred z has its lowest prediction errors on those two source tasks.
PAPER_CASE_STUDY: dict[str, object] = {
    "top_weights": {"task-4": 0.7, "task-3": 0.3},
    "expectation": (
        "mu concentrates on the source goals nearest the unseen goal (paper: task-4 ~0.7, task-3 ~0.3), "
        "and the per-source prediction error is lowest on those same sources"
    ),
}

# The paper's budget (Section 4 and Appendix D): 2M training steps for each source task (the authors' runner
# gives each its own t_max), 5 seeds, 50k steps to infer an unseen task's representation, 2M fine-tuning steps
# (Section 4.2).
PAPER_BUDGET = {"timesteps_per_task": 2_000_000, "seeds": 5, "adapt_steps": 50_000, "finetune_steps": 2_000_000}


def paper_cell(family: str, method_label: str, task: int | str | None) -> tuple[float, float] | None:
    """The paper's ``(mean, std)`` for one cell, or None where the paper has no such figure.

    :param family: ``"spread"``, ``"gather"``, ``"smax-marines"`` or ``"smax-sz"`` (other families have no
        table in the paper).
    :param method_label: row label (``"MATTAR"``, ``"w/o task rep."``, ``"0 task rep."``).
    :param task: the paper's column: the task's number of agents (MPE) or its map name (SMAC, e.g.
        ``"5m_vs_6m"``); None for a task with neither (see :func:`sb3_mattar.benchmark.profiles.paper_key`).
    """
    if task is None:
        return None
    return PAPER_TRANSFER.get(family, {}).get(method_label, {}).get(task)


def paper_weight(family: str, unseen: str, source: str) -> float | None:
    """The paper's Table 6 coefficient of ``source`` in ``unseen``'s representation (map names), or None."""
    return PAPER_WEIGHTS.get(family, {}).get(unseen, {}).get(source)
