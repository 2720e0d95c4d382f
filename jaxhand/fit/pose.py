"""The pose vector as the fitters address it: named index groups, the free DOFs, the
input check, and the wrist's rotation increment.

What it holds: slices and index tuples of the 31-DOF pose (:data:`WRIST_T`,
:data:`WRIST_R`, :data:`FINGER_SLICE`, :data:`FINGER_DOFS`, the per-digit and per-joint
groups), :func:`free_dofs`, :func:`check_pose` and :func:`rotate_wrist`. The order
itself (``DOF_NAMES``) and the joint limits belong to :mod:`jaxhand.hand.skeleton`; errors
against a truth are in :mod:`jaxhand.fit.result`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..errors import FitError
from ..geometry import matrix_to_rotvec_jax, rotvec_to_matrix
from ..hand.skeleton import (DOF_INDEX, DOF_NAMES, FINGER_DOF_IDX, FINGER_DOF_SUFFIXES, FINGERS, LENGTH_DOFS,
                             N_DOF, THUMB_DOFS, WRIST_ROT_DOFS)

__all__ = ["WRIST_T", "WRIST_R", "WRIST_SLICE", "FINGER_SLICE", "FINGER_DOFS", "ALL_DOFS", "DIGIT_DOFS",
           "PIP_DOFS", "DIP_DOFS", "FLEX_DOFS", "PROXIMAL_FLEX", "DISTAL_FLEX", "free_dofs", "check_pose",
           "rotate_wrist"]

#: The wrist translation (mm) and rotation vector (rad) in the pose vector.
WRIST_T = slice(LENGTH_DOFS[0], LENGTH_DOFS[-1] + 1)
WRIST_R = slice(WRIST_ROT_DOFS[0], WRIST_ROT_DOFS[-1] + 1)
#: The hand base (the wrist's 6 DOF) and the 25 finger DOFs after it.
WRIST_SLICE = slice(0, FINGER_DOF_IDX[0])
FINGER_SLICE = slice(FINGER_DOF_IDX[0], None)
FINGER_DOFS = FINGER_DOF_IDX
ALL_DOFS = tuple(range(N_DOF))

#: Each digit's DOFs (thumb, index, middle, ring, little).
DIGIT_DOFS = ((tuple(DOF_INDEX[n] for n in THUMB_DOFS),)
              + tuple(tuple(DOF_INDEX[f"{f}_{s}"] for s in FINGER_DOF_SUFFIXES) for f in FINGERS))
#: The fingers' PIP and DIP flexions (the coupling pairs), and their MP/PIP/DIP flexions.
PIP_DOFS = tuple(DOF_INDEX[f"{f}_pip_flex"] for f in FINGERS)
DIP_DOFS = tuple(DOF_INDEX[f"{f}_dip_flex"] for f in FINGERS)
FLEX_DOFS = tuple(DOF_INDEX[f"{f}_{j}_flex"] for f in FINGERS for j in ("mp", "pip", "dip"))
#: The flexions a curl hypothesis moves by its proximal and by its distal fraction.
PROXIMAL_FLEX = tuple(DOF_INDEX[n] for n in [f"{f}_mp_flex" for f in FINGERS] + ["thumb_cm_abd", "thumb_mp_flex"])
DISTAL_FLEX = tuple(DOF_INDEX[n] for n in [f"{f}_{j}" for f in FINGERS for j in ("pip_flex", "dip_flex")]
                    + ["thumb_ip_flex"])


def free_dofs(freeze_wrist: bool) -> tuple[int, ...]:
    """The DOFs a fit moves: the finger DOFs, or all 31 when the wrist is free."""
    return FINGER_DOFS if freeze_wrist else ALL_DOFS


def check_pose(pose, what="pose"):
    """``pose`` as a float32 (31,) array; a :class:`FitError` naming ``what`` and the DOFs
    for a wrong shape or NaN/inf."""
    p = np.asarray(pose)
    if p.shape != (N_DOF,):
        raise FitError(f"{what} must have shape ({N_DOF},) (one value per DOF in DOF_NAMES), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = [DOF_NAMES[i] for i in np.nonzero(~np.isfinite(p))[0]]
        raise FitError(f"{what} has NaN/inf in {bad}")
    return jnp.asarray(p, jnp.float32)


def rotate_wrist(pose, omega):
    """Left-multiply the wrist rotation by ``exp(omega)`` (world axis through the wrist)."""
    R = rotvec_to_matrix(omega) @ rotvec_to_matrix(pose[WRIST_R])
    return pose.at[WRIST_R].set(matrix_to_rotvec_jax(R))
