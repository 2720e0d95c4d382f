"""jaxhand: hand pose from multi-view silhouettes (octree carving + skeletal hand fitting).

The public API is re-exported here by name; see the README for a tour.
"""

from .compile_cache import configure as _configure_compile_cache
_configure_compile_cache()  # JAX's persistent cache, set before anything compiles (README)
from .errors import (CameraError, CaptureError, CarveError, ConfigError, FitError,
                     JaxhandError, OctreeOverflowError, SilhouetteError)
from .camera import Camera, project, rig, paper_rig, ring_rig, make_camera, look_at
from .hand import (DOF_NAMES, N_DOF, TIP_NAMES, HandModel, HandShape, default_hand, build_hand,
                   skin, fingertips, joint_positions, joint_limits, export_mesh)
from .io import Capture, read_capture, write_capture, pose_to_dict, pose_from_dict
from .silhouette import SilhouetteConfig, extract_masks, validate_mask, open_footage
from .render import render_silhouettes, render_color
from .poses import named_pose, random_poses, base_pose
from .carve import VoxelModel, carve, carve_batch, carve_dense
from .field import Field, build_field, field_distance, field_inside, field_direction
from .fit import (FitResult, FitSettings, LMSettings, PaperSettings, fit_frame, fit_lm,
                  fit_paper, literal_torque, pose_errors)

__version__ = "0.1.0"

__all__ = [
    "JaxhandError", "CameraError", "CaptureError", "SilhouetteError", "CarveError",
    "OctreeOverflowError", "FitError", "ConfigError",
    "Camera", "project", "rig", "paper_rig", "ring_rig", "make_camera", "look_at",
    "DOF_NAMES", "N_DOF", "TIP_NAMES", "HandModel", "HandShape", "default_hand", "build_hand",
    "skin", "fingertips", "joint_positions", "joint_limits", "export_mesh",
    "Capture", "read_capture", "write_capture", "pose_to_dict", "pose_from_dict",
    "SilhouetteConfig", "extract_masks", "validate_mask", "open_footage",
    "render_silhouettes", "render_color", "named_pose", "random_poses", "base_pose",
    "VoxelModel", "carve", "carve_batch", "carve_dense",
    "Field", "build_field", "field_distance", "field_inside", "field_direction",
    "FitResult", "FitSettings", "LMSettings", "PaperSettings", "fit_frame", "fit_lm",
    "fit_paper", "literal_torque", "pose_errors",
]
