"""Start poses for a capture whose hand base is unknown.

What it holds: :func:`pca_hypotheses` (principal axes of the voxel model give the hand's
long axis and palm normal up to sign: four flat-hand starts) and
:func:`init_from_voxels` (each refined by a short LM solve with the wrist free; the
lowest cost wins). It does not fit the fingers (that is :func:`jaxhand.fit.lm.fit_lm`'s
full solve from the start it returns).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import FitError
from ..geometry import matrix_to_rotvec
from ..hand import N_DOF, HandModel
from .lm import fit_lm
from .pose import WRIST_R, WRIST_T

__all__ = ["pca_hypotheses", "init_from_voxels"]

#: Centre of the flat hand's volume in the hand frame (mm), for placing the wrist.
_HAND_CENTROID = np.array([85.0, 8.0, -4.0])
#: LM steps of each hypothesis' short solve (at most the settings' own cap).
_INIT_STEPS = 15


def pca_hypotheses(vm, model: HandModel) -> np.ndarray:
    """Four start poses (4, 31): flat fingers, wrist placed so the hand's long axis and
    palm normal follow the voxel model's first and last principal axes (both signs)."""
    X = np.asarray(vm.centers(), np.float64)
    if len(X) < 10:
        raise FitError("cannot initialise from the voxel model: it has fewer than 10 voxels")
    c = X.mean(0)
    w, V = np.linalg.eigh(np.cov((X - c).T))
    e1, e3 = V[:, 2], V[:, 0]
    scale = model.shape.scale
    out = []
    for s1 in (1.0, -1.0):
        for s3 in (1.0, -1.0):
            x = s1 * e1
            z = s3 * e3
            y = np.cross(z, x)
            R = np.stack([x, y, z], axis=1)
            # (For a left hand the mirror acts in the hand frame, world = R M x, so the
            # same R puts its distal axis and palm normal along x and z.)
            p = np.zeros(N_DOF, np.float32)
            p[WRIST_R] = matrix_to_rotvec(R)
            p[WRIST_T] = c - R @ (_HAND_CENTROID * scale)
            out.append(p)
    return np.stack(out).astype(np.float32)


def init_from_voxels(vm, model: HandModel, field, lm_settings, coverage=None) -> np.ndarray:
    """The best of :func:`pca_hypotheses` after a short LM solve of each with the wrist
    free (31,)."""
    hyp = pca_hypotheses(vm, model)
    s = dataclasses.replace(lm_settings, freeze_wrist=False, max_steps=min(_INIT_STEPS, lm_settings.max_steps))
    best, best_cost = None, np.inf
    for h in hyp:
        r = fit_lm(model, field, h, s, coverage=coverage)
        cost = float(r.trace_cost[-1]) if r.ok else np.inf
        if cost < best_cost:
            best, best_cost = np.asarray(r.pose), cost
    return best if best is not None else hyp[0]
