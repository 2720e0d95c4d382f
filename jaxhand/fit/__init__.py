"""Pose estimation: the paper's force/torque step and its least-squares reformulation."""

from .common import (FitResult, LMSettings, PaperSettings, attraction_forces, inside_rate,
                     literal_torque, outside_penalty, pose_errors)
from .paper import fit_paper, paper_step
from .api import METHODS, FitSettings, fit_frame
from .lm import Coverage, fit_lm, make_coverage, residuals
from .batch import BatchFitResult, fit_batch

__all__ = ["METHODS", "FitSettings", "fit_frame", "FitResult", "LMSettings", "PaperSettings", "attraction_forces", "inside_rate",
           "literal_torque", "outside_penalty", "pose_errors", "fit_paper", "paper_step",
           "fit_lm", "Coverage", "make_coverage", "residuals", "fit_batch", "BatchFitResult"]
