"""The skeletal hand: 31 DOF, a ~2000-vertex surface, and the one skinning function."""

from .skeleton import (DIGITS, DOF_INDEX, DOF_NAMES, FINGERS, LIMITS_DEG, N_DOF, TIP_NAMES,
                       HandShape, joint_limits)
from .model import (HandModel, Kinematics, build_hand, default_hand, dof_frames, fingertips,
                    forward_kinematics, joint_positions, matrix_to_rotvec, mirror_hand, rotvec_to_matrix, skin)
from .export import export_mesh, posed_trimesh
from .profile import HandProfile, hand_dims, load_profile, save_profile

__all__ = [
    "DIGITS", "DOF_INDEX", "DOF_NAMES", "FINGERS", "LIMITS_DEG", "N_DOF", "TIP_NAMES",
    "HandShape", "joint_limits", "HandModel", "Kinematics", "build_hand", "default_hand",
    "dof_frames", "fingertips", "forward_kinematics", "joint_positions", "matrix_to_rotvec", "mirror_hand",
    "rotvec_to_matrix", "skin", "export_mesh", "posed_trimesh",
    "HandProfile", "hand_dims", "load_profile", "save_profile",
]
