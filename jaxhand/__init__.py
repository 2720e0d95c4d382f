"""jaxhand: hand pose from multi-view silhouettes (octree carving + skeletal hand fitting).

The public API is re-exported here by name; see the README for a tour.
"""

from .errors import (CameraError, CaptureError, CarveError, ConfigError, FitError,
                     JaxhandError, SilhouetteError)
from .camera import Camera, project, rig, paper_rig, ring_rig, make_camera, look_at
from .hand import (DOF_NAMES, N_DOF, TIP_NAMES, HandModel, HandShape, default_hand, build_hand,
                   skin, fingertips, joint_positions, joint_limits, export_mesh)

__version__ = "0.1.0"

__all__ = [
    "JaxhandError", "CameraError", "CaptureError", "SilhouetteError", "CarveError",
    "FitError", "ConfigError",
    "Camera", "project", "rig", "paper_rig", "ring_rig", "make_camera", "look_at",
    "DOF_NAMES", "N_DOF", "TIP_NAMES", "HandModel", "HandShape", "default_hand", "build_hand",
    "skin", "fingertips", "joint_positions", "joint_limits", "export_mesh",
]
