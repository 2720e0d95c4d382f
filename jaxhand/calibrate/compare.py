"""A calibration against another of the same rig (an estimate against the truth):
:func:`compare_cameras`, :func:`align_worlds` (the rigid map between two worlds) and
:func:`axes_meeting_point` (where the optical axes meet: the rig's focus, used for the
default comparison cube and the written workspace).

What it does not hold: the calibration itself (:mod:`jaxhand.calibrate.rig`).
"""

from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

from ..camera import Camera
from ..geometry import matrix_to_rotvec

__all__ = ["align_worlds", "axes_meeting_point", "compare_cameras"]


def align_worlds(est: Sequence[Camera], true: Sequence[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """The rigid transform ``X_est = A @ X_true + b`` between two calibrations of the same
    rig (rotation averaged over cameras, translation from the camera centres)."""
    M = sum(np.asarray(e.R, np.float64).T @ np.asarray(t.R, np.float64) for e, t in zip(est, true))
    U, _, Vt = np.linalg.svd(M)
    A = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    ce = np.array([np.asarray(c.center, np.float64) for c in est])
    ct = np.array([np.asarray(c.center, np.float64) for c in true])
    return A, (ce - ct @ A.T).mean(0)


def axes_meeting_point(cams: Sequence[Camera]) -> np.ndarray:
    """The point (3,) mm nearest (least squares) to all cameras' optical axes: the rig's
    focus."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cams:
        d = np.asarray(c.R, np.float64)[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ np.asarray(c.center, np.float64)
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _project(cam: Camera, points) -> np.ndarray:
    """``cv2.projectPoints`` of world points (n, 3) through ``cam``: (n, 2) px."""
    R = np.asarray(cam.R, np.float64)
    uv, _ = cv2.projectPoints(np.asarray(points, np.float64), matrix_to_rotvec(R), np.asarray(cam.t, np.float64),
                              np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64))
    return uv.reshape(-1, 2)


def compare_cameras(est: Sequence[Camera], true: Sequence[Camera], *, align: bool = True,
                    workspace: tuple | None = None) -> dict:
    """Per-camera differences ``{name: {...}}`` between an estimated and a true calibration
    of the same rig: ``focal_rel`` (max |df|/f), ``pp_px`` (principal point distance),
    ``rot_deg`` and ``trans_mm`` (camera orientation and centre), and ``proj_px`` /
    ``proj_rms_px`` (max / RMS distance between the two projections of a 9x9x9 grid of points
    filling the ``workspace`` cube ``(center, size)`` in the true world, mm; default: a
    200 mm cube where the true optical axes meet). This last is what carving sees: it folds
    intrinsics, distortion and pose into pixels. The worlds are matched by
    :func:`align_worlds` when ``align``, else taken as the same frame."""
    A, b = align_worlds(est, true) if align else (np.eye(3), np.zeros(3))
    if workspace is None:
        workspace = (axes_meeting_point(true), 200.0)
    c0, size = np.asarray(workspace[0], np.float64), float(workspace[1])
    g = np.linspace(-size / 2, size / 2, 9)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + c0
    out = {}
    for e, t in zip(est, true):
        Ke, Kt = np.asarray(e.K, np.float64), np.asarray(t.K, np.float64)
        Re, Rt = np.asarray(e.R, np.float64), np.asarray(t.R, np.float64)
        d = np.linalg.norm(_project(e, grid @ A.T + b) - _project(t, grid), axis=1)
        out[e.name] = {"focal_rel": float(max(abs(Ke[0, 0] / Kt[0, 0] - 1), abs(Ke[1, 1] / Kt[1, 1] - 1))),
                       "pp_px": float(np.hypot(*(Ke[:2, 2] - Kt[:2, 2]))),
                       "rot_deg": math.degrees(np.linalg.norm(matrix_to_rotvec(Re @ (Rt @ A.T).T))),
                       "trans_mm": float(np.linalg.norm(np.asarray(e.center, np.float64)
                                                        - (A @ np.asarray(t.center, np.float64) + b))),
                       "proj_px": float(d.max()), "proj_rms_px": float(np.sqrt(np.mean(d * d))),
                       "dist_est": np.asarray(e.dist, np.float64).tolist(),
                       "dist_true": np.asarray(t.dist, np.float64).tolist()}
    return out
