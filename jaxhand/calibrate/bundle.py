"""The bundle adjustment of a camera rig: every camera's intrinsics and distortion, every
camera pose and every board pose at once, minimising the reprojection error of all board
corners in all cameras.

What it holds: the parameter layout, the projection of board corners
(:func:`project_corners`) and its analytic Jacobian (:func:`project_corners_jacobian`),
and the solve (:func:`bundle_adjust`). What it does not hold: the starting values
(per-camera ``cv2.calibrateCamera`` and the placement of everything in one world:
:mod:`jaxhand.calibrate.rig`) nor the board and its detection
(:mod:`jaxhand.calibrate.board`). The distortion formula and the rotations are
:mod:`jaxhand.geometry`'s.

Parameters (NumPy, float64; mm, radians, px): ``intr`` (C, 9) per camera
``fx, fy, cx, cy, k1, k2, p1, p2, k3`` (:data:`INTRINSICS`); ``ext`` (C, 6) the camera's
rotation vector and ``t`` (world -> camera); ``brd`` (F, 6) the board's rotation vector
and ``t`` (board -> world). One observation is one corner: its camera ``cam`` (n,), frame
``frame`` (n,), board coordinates ``points`` (n, 3) and measured pixel ``uv`` (n, 2)
(:class:`Corners`).

The solver is ``scipy.optimize.least_squares`` with MINPACK's Levenberg-Marquardt
(``method="lm"``) on the analytic Jacobian; the Huber loss is a scaling of each corner's
residual pair (:func:`huber_scale`), since MINPACK takes no loss function. Chosen by
measurement against the hand-written Levenberg-Marquardt it replaced, the trust-region
solver (dense or LSMR, with ``jac_sparsity`` or an analytic sparse Jacobian) and optimistix
with a JAX Jacobian: all reach the same minimum; this one was the fastest on a shared CPU
and does not compile per problem size (the table is in ``docs/calibration.md``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import least_squares

from ..errors import CameraError
from ..geometry import distort, distort_jacobian, rotvecs_to_matrices_np, skew

__all__ = ["INTRINSICS", "Corners", "project_corners", "project_corners_jacobian", "huber_scale", "bundle_adjust"]

INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclasses.dataclass(frozen=True)
class Corners:
    """Observed board corners: camera index ``cam`` (n,), frame index ``frame`` (n,),
    position on the board ``points`` (n, 3) mm and where it was seen, ``uv`` (n, 2) px."""

    cam: np.ndarray
    frame: np.ndarray
    points: np.ndarray
    uv: np.ndarray


def _project(intr, ext, brd, cam, frame, points):
    """:func:`project_corners` and the intermediate values its Jacobian needs."""
    Rc, Rb = rotvecs_to_matrices_np(ext[:, :3]), rotvecs_to_matrices_np(brd[:, :3])
    Bw = np.einsum("nij,nj->ni", Rb[frame], points)  # the corner turned into the world
    Cw = np.einsum("nij,nj->ni", Rc[cam], Bw + brd[frame, 3:])  # ... and into the camera
    Xc = Cw + ext[cam, 3:]
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    f = intr[cam]
    xd, yd = distort(x, y, f[:, 4:])
    uv = np.stack([f[:, 0] * xd + f[:, 2], f[:, 1] * yd + f[:, 3]], -1)
    return uv, (Rc, Bw, Cw, Xc[:, 2], x, y, xd, yd, f)


def project_corners(intr, ext, brd, cam, frame, points) -> np.ndarray:
    """Pixels ``(n, 2)`` of board corners ``points`` (n, 3) of board pose ``frame`` (n,)
    seen by camera ``cam`` (n,) (see the module docstring for ``intr``, ``ext``, ``brd``)."""
    return _project(intr, ext, brd, cam, frame, points)[0]


# Gauss-Legendre nodes and weights on [-1, 1]; 8 nodes integrate exp(s [w]x) over s to
# rounding (2e-15) for |w| up to pi, 1e-10 at 2 pi (the error grows like |w|^16).
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(8)


def _left_jacobian(w) -> np.ndarray:
    """SO(3) left Jacobian (m, 3, 3) of rotation vectors (m, 3), NumPy float64, by its
    definition ``J_l(w) = int_0^1 exp(s [w]x) ds``, a quadrature of geometry's rotation
    (geometry's closed form is JAX-only, and a JAX call here compiles per problem size,
    which costs more than the whole solve)."""
    s = (_GL_NODES + 1.0) / 2.0
    return np.tensordot(_GL_WEIGHTS / 2.0, rotvecs_to_matrices_np(s[:, None, None] * np.asarray(w)), axes=1)


def project_corners_jacobian(intr, ext, brd, cam, frame, points):
    """:func:`project_corners` and its derivatives: ``(uv, d_intr, d_ext, d_brd)``, with
    ``d uv / d intr[cam]`` (n, 2, 9), ``d uv / d ext[cam]`` (n, 2, 6) and
    ``d uv / d brd[frame]`` (n, 2, 6) (rotation columns with respect to the rotation-vector
    parameters themselves)."""
    uv, (Rc, Bw, Cw, z, x, y, xd, yd, f) = _project(intr, ext, brd, cam, frame, points)
    n = len(uv)
    one, zero = np.ones(n), np.zeros(n)
    # distort() is affine in its coefficients: column i is distort(x, y, e_i) - (x, y)
    dd = [distort(x, y, e) for e in np.eye(5)]
    d_intr = np.stack([np.stack([xd, zero, one, zero] + [f[:, 0] * (u - x) for u, _ in dd], -1),
                       np.stack([zero, yd, zero, one] + [f[:, 1] * (v - y) for _, v in dd], -1)], 1)
    j11, j12, j22 = distort_jacobian(x, y, f[:, 4:])
    d_uv_xy = np.stack([np.stack([f[:, 0] * j11, f[:, 0] * j12], -1), np.stack([f[:, 1] * j12, f[:, 1] * j22], -1)], -2)
    d_xy_X = np.stack([np.stack([1 / z, zero, -x / z], -1), np.stack([zero, 1 / z, -y / z], -1)], -2)
    A = d_uv_xy @ d_xy_X  # d uv / d X_camera
    d_ext = np.concatenate([A @ (-skew(Cw) @ _left_jacobian(ext[:, :3])[cam]), A], -1)
    B = A @ Rc[cam]  # d uv / d X_world
    d_brd = np.concatenate([B @ (-skew(Bw) @ _left_jacobian(brd[:, :3])[frame]), B], -1)
    return uv, d_intr, d_ext, d_brd


def _block(index, offset: int, d: np.ndarray):
    """Rows, columns and values in the flat Jacobian (2n, n_params) of one parameter block:
    observation k's derivatives ``d[k]`` (2, width) go to columns
    ``offset + width * index[k] + (0 .. width-1)``."""
    n, _, width = d.shape
    rows = np.broadcast_to(np.arange(2 * n).reshape(n, 2, 1), d.shape)
    cols = np.broadcast_to((offset + width * np.asarray(index))[:, None, None] + np.arange(width), d.shape)
    return rows.ravel(), cols.ravel(), d.ravel()


def huber_scale(r, huber_px: float):
    """The Huber loss of each corner's error, as a scaled residual for least squares.

    ``r`` (n, 2) px. Returns ``s`` (n,) and ``c`` (n,) such that ``|s r|^2`` is the Huber
    cost of the corner's distance ``e = |r|`` (``e^2`` up to ``huber_px``, then
    ``2 huber_px e - huber_px^2``) and the Jacobian of ``s r`` is
    ``s J + c r (r^T J)`` for ``J = dr/dp``. Both are continuous at ``e = huber_px``."""
    k = float(huber_px)
    e = np.hypot(r[:, 0], r[:, 1])
    big = e > k
    eb = np.where(big, e, 2.0 * k)  # any value above k where the corner is an inlier (masked below)
    sb = np.sqrt(2.0 * k / eb - (k / eb) ** 2)
    return np.where(big, sb, 1.0), np.where(big, -k * (eb - k) / (eb ** 4 * sb), 0.0)


def bundle_adjust(intr, ext, brd, corners: Corners, *, free_intr, free_cams, free_boards,
                  huber_px: float | None = 1.0, max_nfev: int = 200):
    """Refine ``intr`` (C, 9), ``ext`` (C, 6) and ``brd`` (F, 6) from their starting values
    to minimise the reprojection error of ``corners``; returns refined copies.

    What moves: the intrinsics where ``free_intr`` (9,) is True (the same in every camera;
    k3 left fixed is the usual choice), the poses of the cameras where ``free_cams`` (C,)
    and of the boards where ``free_boards`` (F,) is True (the world's own camera or board
    pose stays fixed). ``huber_px``: a Huber loss on each corner's reprojection distance,
    quadratic up to ``huber_px`` px (None: plain least squares; see :func:`huber_scale`).
    Raises :class:`CameraError` if the solve does not end finite."""
    if huber_px is not None and not huber_px > 0:
        raise CameraError(f"bundle adjustment: huber_px must be > 0 px or None, got {huber_px}")
    shapes = [np.shape(intr), np.shape(ext), np.shape(brd)]
    start = np.concatenate([np.ravel(intr), np.ravel(ext), np.ravel(brd)]).astype(np.float64)
    free = np.concatenate([np.tile(np.asarray(free_intr, bool), len(intr)),
                           np.repeat(np.asarray(free_cams, bool), 6), np.repeat(np.asarray(free_boards, bool), 6)])
    ends = np.cumsum([int(np.prod(s)) for s in shapes])[:-1]
    obs = (corners.cam, corners.frame, corners.points)

    def unpack(x):
        full = start.copy()
        full[free] = x
        return [p.reshape(s) for p, s in zip(np.split(full, ends), shapes)]

    def residual(x):
        r = project_corners(*unpack(x), *obs) - corners.uv
        return (r if huber_px is None else huber_scale(r, huber_px)[0][:, None] * r).ravel()

    def jacobian(x):
        uv, *blocks = project_corners_jacobian(*unpack(x), *obs)
        if huber_px is not None:
            r = uv - corners.uv
            s, c = huber_scale(r, huber_px)
            blocks = [s[:, None, None] * d + c[:, None, None] * r[:, :, None] * (r[:, None, :] @ d) for d in blocks]
        J = np.zeros((2 * len(uv), start.size))
        for index, offset, d in zip((corners.cam, corners.cam, corners.frame), (0, *ends), blocks):
            rows, cols, vals = _block(index, offset, d)
            J[rows, cols] = vals
        return J[:, free]

    sol = least_squares(residual, start[free], jac=jacobian, method="lm", x_scale="jac",
                        ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=max_nfev)
    if not np.all(np.isfinite(sol.x)):
        raise CameraError("bundle adjustment: the solve did not end finite; check the detections and the "
                          "per-camera calibrations it started from")
    return tuple(unpack(sol.x))
