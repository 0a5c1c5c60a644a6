"""Evaluation: trajectory ATE (rigid alignment) and the 3DMatch pair-registration protocol."""
from .pairs import evaluate_pairs, format_table, transformation_rmse
from .trajectory import absolute_trajectory_error, evaluate_trajectory_files, rigid_alignment

__all__ = ["absolute_trajectory_error", "evaluate_trajectory_files", "rigid_alignment",
           "evaluate_pairs", "format_table", "transformation_rmse"]
