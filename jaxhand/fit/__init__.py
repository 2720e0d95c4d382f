"""Pose estimation: the paper's force/torque step and its least-squares reformulation.

The modules, each one concern: ``settings`` (every settings class, ``METHODS``,
``needs_coverage``), ``pose`` (index groups of the pose vector, the input check),
``result`` (``FitResult``, ``BatchFitResult``, ``pose_errors``), ``penalty`` (the outside
penalty both methods measure), ``paper`` (the literal method), ``coverage`` (the silhouette
contour data), ``objective`` (the ``lm`` residual vector and its explicit Jacobian), ``lm``
(the Levenberg-Marquardt solve and its start hypotheses), ``init`` (start poses from the
voxels), ``api`` (one frame end to end: ``fit_frame``), ``batch`` (many frames), ``track``
(sequences), ``shape`` (per-user shape calibration) and ``__main__`` (the command line);
``common`` re-exports the names it held before the split.
"""

from .settings import METHODS, FitSettings, LMSettings, PaperSettings, ShapeSettings, TrackSettings, needs_coverage
from .pose import FINGER_DOFS
from .result import BatchFitResult, FitResult, pose_errors
from .penalty import inside_rate, outside_penalty
from .paper import attraction_forces, fit_paper, literal_torque, paper_step
from .coverage import Coverage, make_coverage
from .objective import residuals
from .lm import fit_lm
from .api import carve_and_field, fit_frame, hand_centre
from .batch import fit_batch

__all__ = ["METHODS", "needs_coverage", "FINGER_DOFS", "hand_centre", "carve_and_field", "FitSettings", "fit_frame",
           "FitResult", "LMSettings", "PaperSettings", "TrackSettings", "ShapeSettings", "attraction_forces",
           "inside_rate", "literal_torque", "outside_penalty", "pose_errors", "fit_paper", "paper_step",
           "fit_lm", "Coverage", "make_coverage", "residuals", "fit_batch", "BatchFitResult"]
