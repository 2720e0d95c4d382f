"""Pose estimation: the paper's force/torque step and its least-squares reformulation."""

from .common import (FINGER_DOFS, FitResult, LMSettings, PaperSettings, attraction_forces, inside_rate,
                     literal_torque, needs_coverage, outside_penalty, pose_errors)
from .paper import fit_paper, paper_step
from .api import METHODS, FitSettings, carve_and_field, fit_frame, hand_centre
from .lm import Coverage, fit_lm, make_coverage, residuals
from .batch import BatchFitResult, fit_batch

__all__ = ["METHODS", "needs_coverage", "FINGER_DOFS", "hand_centre", "carve_and_field", "FitSettings", "fit_frame", "FitResult", "LMSettings", "PaperSettings", "attraction_forces", "inside_rate",
           "literal_torque", "outside_penalty", "pose_errors", "fit_paper", "paper_step",
           "fit_lm", "Coverage", "make_coverage", "residuals", "fit_batch", "BatchFitResult"]
