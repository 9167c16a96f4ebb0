import os

from sb3_mattar import envs  # noqa: F401  (registers the mattar/ gymnasium ids)
from sb3_mattar.common.layout import EntityGroup, EntityLayout, LayoutError
from sb3_mattar.common.team_env import TaskContractError, TeamEnv
from sb3_mattar.common.vec_env import TeamVecEnv, get_layout, make_team_vec_env
from sb3_mattar.mattar import MATTAR, MATTARCheckpointCallback, PINPolicy
from sb3_mattar.mattar.saving import UnsafeModelFileError
from sb3_mattar.mattar.task_rep import TaskRepresentation, orthonormal_representations

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = [
    "EntityGroup",
    "EntityLayout",
    "LayoutError",
    "MATTAR",
    "MATTARCheckpointCallback",
    "PINPolicy",
    "TaskContractError",
    "TeamEnv",
    "TeamVecEnv",
    "UnsafeModelFileError",
    "get_layout",
    "make_team_vec_env",
    "TaskRepresentation",
    "orthonormal_representations",
]
