"""Old import paths (``jaxhand.fit.common``), kept working: a re-export only.

Before the split this module held the settings, the result type, the outside penalty, the
literal torque and the pose bookkeeping. They now live in :mod:`jaxhand.fit.settings`,
:mod:`jaxhand.fit.result`, :mod:`jaxhand.fit.penalty`, :mod:`jaxhand.fit.paper` and
:mod:`jaxhand.fit.pose`; import them from there (or from :mod:`jaxhand.fit`).
"""

from __future__ import annotations

from .paper import attraction_forces, literal_torque
from .penalty import inside_rate, outside_distance, outside_penalty
from .pose import ALL_DOFS, FINGER_DOFS, check_pose, free_dofs, rotate_wrist
from .result import FitResult, pose_errors
from .settings import METHODS, LMSettings, PaperSettings, needs_coverage

__all__ = ["PaperSettings", "LMSettings", "FitResult", "outside_distance", "outside_penalty",
           "attraction_forces", "literal_torque", "inside_rate", "pose_errors", "free_dofs",
           "FINGER_DOFS", "ALL_DOFS", "METHODS", "needs_coverage", "check_pose", "rotate_wrist"]
