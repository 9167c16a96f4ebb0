"""Transfer benchmark: the paper's MPE and SMAC (on SMAX) tables, Table 6 and the case study in one command.

``python -m sb3_mattar.benchmark transfer --family spread --profile quick --out results/spread``;
see :mod:`sb3_mattar.benchmark.cli` for every command and :mod:`sb3_mattar.benchmark.suite` for
the files it writes.
"""

from sb3_mattar.benchmark.profiles import FAMILIES, METHODS, PROFILES, Family, Method, Profile
from sb3_mattar.benchmark.runner import RunFailedError, run_grid
from sb3_mattar.benchmark.spec import RunSpec
from sb3_mattar.benchmark.suite import finetune_benchmark, rebuild_report, resolve_config, transfer_benchmark

__all__ = [
    "FAMILIES",
    "METHODS",
    "PROFILES",
    "Family",
    "Method",
    "Profile",
    "RunFailedError",
    "RunSpec",
    "finetune_benchmark",
    "rebuild_report",
    "resolve_config",
    "run_grid",
    "transfer_benchmark",
]
