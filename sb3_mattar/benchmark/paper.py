"""The paper's published figures, shown beside ours in every table (paper Tables 4-6, Section 3).

Cells are ``(mean, std)`` success rates over the paper's five seeds. Keys are the task's size
(number of agents), exactly as the paper's column headers.
"""

from __future__ import annotations

# Table 4: Spread (discrete MPE), rows MATTAR and the two ablations.
# Table 5: Gather (discrete MPE).
PAPER_TRANSFER: dict[str, dict[str, dict[int, tuple[float, float]]]] = {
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
}  # fmt: skip

# The paper's source and unseen tasks of each MPE family (Tables 4 and 5).
PAPER_TASKS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "spread": ((2, 4, 7, 9), (3, 5, 6, 8)),
    "gather": ((2, 4, 7, 9), (3, 5, 10, 15)),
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

# The paper's budget (Section 4 and Appendix D): 2M training steps, 5 seeds, 50k steps to infer
# an unseen task's representation, 2M fine-tuning steps (Section 4.2).
PAPER_BUDGET = {"timesteps": 2_000_000, "seeds": 5, "adapt_steps": 50_000, "finetune_steps": 2_000_000}


def paper_cell(family: str, method_label: str, task_size: int | None) -> tuple[float, float] | None:
    """The paper's ``(mean, std)`` for one cell, or None where the paper has no such figure.

    :param family: ``"spread"`` or ``"gather"`` (other families have no table in the paper).
    :param method_label: row label (``"MATTAR"``, ``"w/o task rep."``, ``"0 task rep."``).
    :param task_size: the task's number of agents, or None for a task with no size.
    """
    if task_size is None:
        return None
    return PAPER_TRANSFER.get(family, {}).get(method_label, {}).get(task_size)
