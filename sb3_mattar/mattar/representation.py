"""Deprecated: phase 1 and transfer are methods of :class:`~sb3_mattar.MATTAR` (:mod:`sb3_mattar.mattar.mattar`),
their parts in :mod:`~sb3_mattar.mattar.phase1` and :mod:`~sb3_mattar.mattar.transfer`. This module goes in the
next release."""

import warnings

from sb3_mattar.mattar.mattar import infer_task_representation

warnings.warn(
    "sb3_mattar.mattar.representation is deprecated: use sb3_mattar.infer_task_representation (or MATTAR's methods)",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = ["infer_task_representation"]
