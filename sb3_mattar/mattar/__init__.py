from sb3_mattar.mattar.buffers import EpisodeBatch, EpisodeBuffer
from sb3_mattar.mattar.checkpoint import CheckpointError, MATTARCheckpointCallback
from sb3_mattar.mattar.mattar import MATTAR
from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition
from sb3_mattar.mattar.policies import PINPolicy
from sb3_mattar.mattar.saving import UnsafeModelFileError
from sb3_mattar.mattar.task_registry import TaskInfo
from sb3_mattar.mattar.task_rep import TaskRepresentation, orthonormal_representations

__all__ = [
    "MATTAR",
    "CheckpointError",
    "MATTARCheckpointCallback",
    "MultiTaskValueDecomposition",
    "EpisodeBatch",
    "EpisodeBuffer",
    "PINPolicy",
    "TaskInfo",
    "TaskRepresentation",
    "UnsafeModelFileError",
    "orthonormal_representations",
]
