"""jaxhand: hand pose from multi-view silhouettes (octree carving + skeletal hand fitting)."""

from .errors import (CameraError, CaptureError, CarveError, ConfigError, FitError,
                     JaxhandError, SilhouetteError)
from .camera import Camera, project, rig, paper_rig, ring_rig, make_camera, look_at

__all__ = [
    "JaxhandError", "CameraError", "CaptureError", "SilhouetteError", "CarveError",
    "FitError", "ConfigError",
    "Camera", "project", "rig", "paper_rig", "ring_rig", "make_camera", "look_at",
]
