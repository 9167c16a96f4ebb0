from sb3_mattar.mattar.task_rep import TaskRepresentation, orthonormal_representations

__all__ = ["TaskRepresentation", "orthonormal_representations"]
