"""Rig calibration from checkerboard images: every camera's intrinsics and distortion, and
all cameras' extrinsics in one world frame, refined jointly; plus a synthetic board renderer.

Input: a folder per camera with the board images (PNG/JPEG), the same frame names for the
same instant in every camera (not every camera needs to see the board in every frame)::

    BOARD_DIR/<camera name>/<frame>.png

Method (see ``docs/calibration.md``):

1. Corners: ``cv2.findChessboardCorners`` + ``cv2.cornerSubPix``, then put in one canonical
   order (see :func:`detect_corners`) so that every camera numbers the corners alike.
2. Per camera: ``cv2.calibrateCamera`` (Zhang) gives K, distortion and the board pose in each
   view it saw.
3. Chain: the world is the board's first pose (the first frame, in natural order, in which
   any camera found the board) or a chosen camera; a breadth-first walk over the
   camera <-> frame graph places every camera and every board pose in it.
4. Bundle adjustment (Levenberg-Marquardt with an analytic Jacobian, Huber loss): every
   camera's ``fx, fy, cx, cy, k1, k2, p1, p2 (, k3)`` and pose and every board pose at once,
   minimising the reprojection error of all corners in all cameras. Chained stereo pairs
   would leave each link's error in the chain; the joint solve spreads it and uses every
   view in which two or more cameras saw the board.

Run ``python -m jaxhand.calibrate BOARD_DIR --out cameras.json [--board 9x6 --square 25]``,
or ``python -m jaxhand.calibrate --make-example DIR`` for a synthetic worked example.
Lengths are mm (the square size sets the scale), angles radians in code.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections import deque
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from .camera import Camera, cameras_from_dicts, cameras_to_dicts, make_camera, rig
from .errors import CameraError, CaptureError

__all__ = [
    "Board",
    "CalibrationResult",
    "detect_corners",
    "detect_folder",
    "calibrate_rig",
    "calibrate_folder",
    "render_board_images",
    "example_board_poses",
    "make_example",
    "compare_cameras",
    "align_worlds",
    "main",
]


# --------------------------------------------------------------------------- the board


@dataclasses.dataclass(frozen=True)
class Board:
    """A checkerboard: ``cols`` x ``rows`` *inner* corners (OpenCV's ``patternSize``),
    squares of ``square`` mm. Board frame: corner ``(i, j)`` (column i, row j) is at
    ``(i * square, j * square, 0)``; Z = X x Y points into the board, away from a camera that
    sees its printed side. The square diagonal to corner (0, 0) on the outside is black.

    One of ``cols``, ``rows`` must be odd and the other even: only then do the two ends of the
    board differ, so that every camera can number the corners in the same order."""

    cols: int = 9
    rows: int = 6
    square: float = 25.0

    def __post_init__(self):
        if not (isinstance(self.cols, int) and isinstance(self.rows, int) and self.cols >= 3 and self.rows >= 3):
            raise CameraError(f"board: cols and rows (inner corners) must be integers >= 3, got {self.cols}x{self.rows}")
        if (self.cols + self.rows) % 2 == 0:
            raise CameraError(f"board {self.cols}x{self.rows}: one count of inner corners must be odd and the other "
                              "even (e.g. 9x6), else the board looks the same turned by 180 degrees and cameras "
                              "cannot agree on the corner order")
        if not (math.isfinite(self.square) and self.square > 0):
            raise CameraError(f"board: square must be > 0 mm, got {self.square}")

    @classmethod
    def parse(cls, spec: str, square: float = 25.0) -> "Board":
        """``"9x6"`` -> ``Board(9, 6, square)``."""
        try:
            c, r = (int(v) for v in spec.lower().split("x"))
        except ValueError:
            raise CameraError(f"--board {spec!r}: expected inner corners as COLSxROWS, e.g. 9x6") from None
        return cls(c, r, float(square))

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> np.ndarray:
        """``(cols * rows, 3)`` corner positions in the board frame (mm), OpenCV order: row by
        row, column index fastest."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(self.n_corners)], axis=1)

    @property
    def center(self) -> np.ndarray:
        """The middle of the corner grid in the board frame (mm)."""
        return np.array([(self.cols - 1) / 2 * self.square, (self.rows - 1) / 2 * self.square, 0.0])


# --------------------------------------------------------------------------- detection


def _to_gray(image, where) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise CameraError(f"{where}: expected a uint8 image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise CameraError(f"{where}: expected (H, W) or (H, W, 3), got {img.shape}")
    return img


def _sample(gray, pts) -> np.ndarray:
    """Mean intensity in a 3x3 neighbourhood of each point (bilinear)."""
    out = []
    for x, y in pts:
        patch = cv2.getRectSubPix(gray, (3, 3), (float(x), float(y)))
        out.append(float(patch.mean()))
    return np.asarray(out)


def _canonical_order(gray, corners, board: Board) -> np.ndarray:
    """Reorder detected corners ``(rows*cols, 2)`` so that the board's X, Y axes appear with
    the handedness of a board seen from its printed side (X x Y away from the camera) and the
    squares diagonal to corner 0 are dark. The detector may start at any of the four ends."""
    g = corners.reshape(board.rows, board.cols, 2)
    dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    if dx[0] * dy[1] - dx[1] * dy[0] < 0:  # mirrored numbering: flip the columns
        g = g[:, ::-1]
    dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    c0 = g[0, 0]
    diag = _sample(gray, [c0 - 0.5 * dx - 0.5 * dy, c0 + 0.5 * dx + 0.5 * dy]).mean()
    off = _sample(gray, [c0 + 0.5 * dx - 0.5 * dy, c0 - 0.5 * dx + 0.5 * dy]).mean()
    if diag > off:  # started at the far end: turn by 180 degrees (keeps handedness)
        g = g[::-1, ::-1]
    return np.ascontiguousarray(g.reshape(-1, 2))


def detect_corners(image, board: Board, *, where: str = "image") -> np.ndarray | None:
    """The board's inner corners in one image, ``(cols * rows, 2)`` px in canonical order
    (matching :meth:`Board.object_points`), or None when the board is not found.

    Detection is ``cv2.findChessboardCorners`` then ``cv2.cornerSubPix`` with a window of
    about a third of the corner spacing."""
    gray = _to_gray(image, where)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not ok or corners is None or len(corners) != board.n_corners:
        return None
    corners = corners.reshape(-1, 2).astype(np.float32)
    g = corners.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=-1).min(), np.linalg.norm(np.diff(g, axis=1), axis=-1).min())
    win = int(np.clip(spacing / 3, 2, 11))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    corners = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2), (win, win), (-1, -1), crit).reshape(-1, 2)
    return _canonical_order(gray, corners.astype(np.float64), board)


def detect_folder(board_dir, board: Board):
    """Detect the board in ``BOARD_DIR/<camera>/<frame>.png``.

    Returns ``(camera_names, frames, sizes, detections)``: camera names (sub-folder names in
    natural order), all frame names, ``{camera: (width, height)}`` and
    ``{(camera, frame): corners (M, 2)}`` for the images where the board was found."""
    from . import files as io

    root = Path(board_dir)
    if not root.is_dir():
        raise CaptureError(f"{root}: board image folder not found")
    folders = sorted((p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")),
                     key=lambda p: io.natural_key(p.name))
    if not folders:
        raise CaptureError(f"{root}: no camera folders; expected {root}/<camera>/<frame>.png")
    names, sizes, detections, frames = [], {}, {}, set()
    for d in folders:
        files = io.list_images(d, where=f"{d} (camera {d.name!r})")
        if not files:
            raise CaptureError(f"{d} (camera {d.name!r}): no images")
        names.append(d.name)
        for frame, p in files.items():
            img = io.read_image(p)
            size = (img.shape[1], img.shape[0])
            if sizes.setdefault(d.name, size) != size:
                raise CaptureError(f"{p}: image is {size[0]}x{size[1]}, other images of camera {d.name!r} are "
                                   f"{sizes[d.name][0]}x{sizes[d.name][1]}")
            frames.add(frame)
            c = detect_corners(img, board, where=str(p))
            if c is not None:
                detections[(d.name, frame)] = c
    return names, sorted(frames, key=io.natural_key), sizes, detections


# --------------------------------------------------------------------------- geometry helpers


def _rodrigues(rvecs: np.ndarray) -> np.ndarray:
    """``(..., 3)`` rotation vectors -> ``(..., 3, 3)`` matrices (vectorised)."""
    rvecs = np.asarray(rvecs, dtype=np.float64)
    th = np.linalg.norm(rvecs, axis=-1, keepdims=True)
    small = th < 1e-12
    k = rvecs / np.where(small, 1.0, th)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    Kx = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1), np.stack([-ky, kx, zero], -1)], -2)
    s, c = np.sin(th)[..., None], np.cos(th)[..., None]
    R = np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)
    return np.where(small[..., None], np.eye(3) + _skew(rvecs), R)


def _skew(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)


def _rvec(R) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def _distort(x, y, dist):
    dist = np.asarray(dist, dtype=np.float64)
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _undistort_normalized(xd, yd, dist, *, iters: int = 20, tol: float = 1e-13, jacobian: bool = False):
    """Invert the OpenCV distortion model by Newton's method (analytic 2x2 Jacobian), from
    the distorted point as the first guess; accurate to ``tol`` where the model is
    invertible (it converges in a few steps for ordinary lenses). With ``jacobian`` also
    returns the distortion Jacobian ``(j11, j12, j21, j22)`` at the solution."""
    k1, k2, p1, p2, k3 = (float(v) for v in np.ravel(dist)[:5])
    x, y = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)

    def step(x, y):
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        rx = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * xx) - xd
        ry = y * radial + p1 * (r2 + 2 * yy) + 2 * p2 * xy - yd
        j11 = radial + 2 * xx * drad + 2 * p1 * y + 6 * p2 * x
        j12 = 2 * xy * drad + 2 * p1 * x + 2 * p2 * y
        j22 = radial + 2 * yy * drad + 6 * p1 * y + 2 * p2 * x
        return rx, ry, j11, j12, j22

    for _ in range(iters):
        rx, ry, j11, j12, j22 = step(x, y)
        if max(np.abs(rx).max(initial=0), np.abs(ry).max(initial=0)) < tol:
            break
        det = j11 * j22 - j12 * j12
        x -= (j22 * rx - j12 * ry) / det
        y -= (-j12 * rx + j11 * ry) / det
    if jacobian:
        _, _, j11, j12, j22 = step(x, y)
        return x, y, (j11, j12, j12, j22)
    return x, y


def _camera_rays(cam: Camera, ss: int) -> np.ndarray:
    """Normalised rays ``(H*ss, W*ss, 3)`` (z = 1) through ``ss`` x ``ss`` sub-pixel samples of
    every pixel, distortion inverted: exactly (Newton) at the pixel centres, then to the
    samples by the first-order expansion of the inverse (error ~1e-5 px for ordinary lenses)."""
    K, dist = np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64)
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    yn = (v - K[1, 2]) / K[1, 1]
    xn = (u - K[0, 2] - K[0, 1] * yn) / K[0, 0]
    x, y, (j11, j12, _, j22) = _undistort_normalized(xn, yn, dist, jacobian=True)
    det = j11 * j22 - j12 * j12
    i11, i12, i22 = j22 / det, -j12 / det, j11 / det  # inverse of the symmetric Jacobian
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    rays = np.ones((cam.height, ss, cam.width, ss, 3))
    for a, da in enumerate(sub):  # vertical offset
        for b, db in enumerate(sub):  # horizontal offset
            dyn = da / K[1, 1]
            dxn = (db - K[0, 1] * dyn) / K[0, 0]
            rays[:, a, :, b, 0] = x + i11 * dxn + i12 * dyn
            rays[:, a, :, b, 1] = y + i12 * dxn + i22 * dyn
    return rays.reshape(cam.height * ss, cam.width * ss, 3)


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian ``(n, 3, 3)`` of rotation vectors ``(n, 3)``:
    ``exp([w + dw]) ~ exp([J_l(w) dw]) exp([w])``."""
    th = np.linalg.norm(w, axis=-1)[:, None, None]
    Wx = _skew(w)
    safe = np.where(th < 1e-8, 1.0, th)
    a = np.where(th < 1e-8, 0.5, (1 - np.cos(safe)) / safe**2)
    b = np.where(th < 1e-8, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + a * Wx + b * (Wx @ Wx)


def _ba_project(intr, ext, brd, oc, of, P, *, jac: bool = False):
    """Project board corners for the bundle adjustment.

    ``intr`` (C, 9) ``fx, fy, cx, cy, k1, k2, p1, p2, k3``; ``ext`` (C, 6) camera rotation
    vector and t (world -> camera); ``brd`` (F, 6) board rotation vector and t (board ->
    world); ``oc``, ``of`` (n,) camera and frame of each observed corner, ``P`` (n, 3) its
    board coordinates (mm). Returns ``uv`` (n, 2) and with ``jac`` the derivatives
    ``d uv / d intr`` (n, 2, 9), ``d uv / d ext[oc]`` (n, 2, 6), ``d uv / d brd[of]`` (n, 2, 6)
    (rotation columns w.r.t. the rotation-vector parameters themselves)."""
    wc, tc = ext[:, :3], ext[:, 3:]
    wb, tb = brd[:, :3], brd[:, 3:]
    Rc, Rb = _rodrigues(wc), _rodrigues(wb)
    Bw = np.einsum("nij,nj->ni", Rb[of], P)
    Xw = Bw + tb[of]
    Cw = np.einsum("nij,nj->ni", Rc[oc], Xw)
    Xc = Cw + tc[oc]
    z = Xc[:, 2]
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    I = intr[oc]
    fx, fy = I[:, 0], I[:, 1]
    k1, k2, p1, p2, k3 = (I[:, 4 + i] for i in range(5))
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * xx)
    yd = y * radial + p1 * (r2 + 2 * yy) + 2 * p2 * xy
    uv = np.stack([fx * xd + I[:, 2], fy * yd + I[:, 3]], -1)
    if not jac:
        return uv
    n = len(uv)
    one, zero = np.ones(n), np.zeros(n)
    r4 = r2 * r2
    d_intr = np.empty((n, 2, 9))
    d_intr[:, 0] = np.stack([xd, zero, one, zero, fx * x * r2, fx * x * r4, fx * 2 * xy, fx * (r2 + 2 * xx),
                             fx * x * r4 * r2], -1)
    d_intr[:, 1] = np.stack([zero, yd, zero, one, fy * y * r2, fy * y * r4, fy * (r2 + 2 * yy), fy * 2 * xy,
                             fy * y * r4 * r2], -1)
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    j11 = radial + 2 * xx * drad + 2 * p1 * y + 6 * p2 * x
    j12 = 2 * xy * drad + 2 * p1 * x + 2 * p2 * y
    j22 = radial + 2 * yy * drad + 6 * p1 * y + 2 * p2 * x
    d_uv_xy = np.stack([np.stack([fx * j11, fx * j12], -1), np.stack([fy * j12, fy * j22], -1)], -2)
    d_xy_X = np.stack([np.stack([1 / z, zero, -x / z], -1), np.stack([zero, 1 / z, -y / z], -1)], -2)
    A = d_uv_xy @ d_xy_X  # d uv / d Xc
    d_ext = np.concatenate([A @ (-_skew(Cw) @ _left_jacobian(wc)[oc]), A], -1)
    B = A @ Rc[oc]  # d uv / d Xw
    d_brd = np.concatenate([B @ (-_skew(Bw) @ _left_jacobian(wb)[of]), B], -1)
    return uv, d_intr, d_ext, d_brd


def _levenberg_marquardt(fun, jac, x0, *, huber_px: float | None = None, max_iter: int = 100,
                         ftol: float = 1e-12, xtol: float = 1e-12):
    """Minimise ``sum rho(|r_k|)`` over 2-D residual pairs ``r_k`` (``fun(x)`` is the flat
    residual, ``jac(x)`` its dense Jacobian): Levenberg-Marquardt on the normal equations with
    Marquardt's diagonal scaling; the Huber loss ``rho`` (quadratic up to ``huber_px``) by
    iteratively reweighted least squares. The normal matrix is only ``n_params`` squared, so a
    step costs one ``J^T J`` product."""

    def weights_and_cost(r):
        e = np.hypot(r[0::2], r[1::2])
        if huber_px is None:
            return np.ones_like(r), float(np.sum(e * e))
        k = float(huber_px)
        w = np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))
        return np.repeat(w, 2), float(np.sum(np.where(e <= k, e * e, 2 * k * e - k * k)))

    x = np.asarray(x0, dtype=np.float64).copy()
    r = fun(x)
    w, cost = weights_and_cost(r)
    lam = 1e-3
    for _ in range(max_iter):
        J = jac(x)
        Jw = J * w[:, None]
        H = J.T @ Jw
        g = Jw.T @ r
        d = np.sqrt(np.maximum(np.diag(H), 1e-300))
        Hs, gs = H / np.outer(d, d), g / d
        improved = False
        while lam < 1e12:
            try:
                step = -np.linalg.solve(Hs + lam * np.eye(len(x)), gs) / d
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = x + step
            r_new = fun(x_new)
            w_new, cost_new = weights_and_cost(r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                improved = True
                break
            lam *= 10
        if not improved:
            break
        done = cost - cost_new <= ftol * max(cost, 1e-300) or np.linalg.norm(step) <= xtol * (np.linalg.norm(x) + xtol)
        x, r, w, cost = x_new, r_new, w_new, cost_new
        lam = max(lam / 10, 1e-12)
        if done:
            break
    return x


# --------------------------------------------------------------------------- calibration


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """Calibrated cameras (world frame ``world``), board poses ``{frame: (R, t)}`` board ->
    world, and per camera: ``rms_px`` (RMS corner reprojection error after the joint
    refinement), ``max_px``, ``initial_rms_px`` (``cv2.calibrateCamera`` alone) and
    ``n_views`` (images where the board was found)."""

    cameras: list
    board_poses: dict
    rms_px: dict
    max_px: dict
    initial_rms_px: dict
    n_views: dict
    world: str
    board: Board

    def report(self) -> str:
        lines = [f"world frame: {self.world}; board {self.board.cols}x{self.board.rows}, {self.board.square:g} mm squares",
                 f"{'camera':<12} {'views':>5} {'rms px':>8} {'max px':>8} {'rms px (per camera)':>20}"]
        for c in self.cameras:
            n = c.name
            lines.append(f"{n:<12} {self.n_views[n]:>5} {self.rms_px[n]:>8.3f} {self.max_px[n]:>8.3f} "
                         f"{self.initial_rms_px[n]:>20.3f}")
        return "\n".join(lines)


_N_INTR = 9  # fx, fy, cx, cy, k1, k2, p1, p2, k3


def calibrate_rig(detections: Mapping[tuple[str, str], np.ndarray], sizes: Mapping[str, tuple[int, int]],
                  board: Board, *, camera_names: Sequence[str] | None = None, world: str | None = None,
                  fix_k3: bool = True, refine: bool = True, huber_px: float | None = 1.0,
                  min_views: int = 3) -> CalibrationResult:
    """Calibrate from corner detections ``{(camera, frame): (M, 2)}``.

    ``sizes``: ``{camera: (width, height)}``. ``world``: None for the board's first pose (the
    first frame, in natural order, where any camera found the board), ``"frame:<name>"`` for
    the board pose of that frame, or a camera name (that camera's frame becomes the world).
    ``fix_k3`` keeps k3 at 0 (poorly determined by a board that does not reach the image
    corners; free it for wide-angle lenses). ``refine``: run the joint bundle adjustment,
    with a Huber loss on each corner's reprojection distance beyond ``huber_px`` (None:
    plain least squares).
    Raises :class:`CameraError` for a camera that never sees the board (or sees it in fewer
    than ``min_views`` images) and for a camera linked to the world by no shared board view.
    """
    from . import files as io

    names = list(camera_names) if camera_names is not None else sorted(sizes, key=io.natural_key)
    if not detections:
        raise CameraError(f"the board ({board.cols}x{board.rows} inner corners) was not found in any image of "
                          f"cameras {names}; check --board (inner corners, not squares), focus and lighting")
    frames_all = sorted({f for _, f in detections}, key=io.natural_key)
    obj = board.object_points().astype(np.float32)
    per_cam = {}
    for n in names:
        fr = [f for f in frames_all if (n, f) in detections]
        if not fr:
            raise CameraError(f"camera {n!r} never sees the board (found in 0 of its images); "
                              "take board images that this camera sees")
        if len(fr) < min_views:
            raise CameraError(f"camera {n!r} sees the board in only {len(fr)} image(s) {fr}; at least {min_views} "
                              "(better 10+) with the board tilted in different directions are needed for its intrinsics")
        flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj] * len(fr), [detections[(n, f)].astype(np.float32).reshape(-1, 1, 2) for f in fr],
            tuple(int(v) for v in sizes[n]), None, None, flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10))
        per_cam[n] = {"K": K, "dist": np.ravel(dist)[:5], "rms": float(rms),
                      "poses": {f: (_rodrigues(np.ravel(rv)), np.ravel(tv)) for f, rv, tv in zip(fr, rvecs, tvecs)}}

    # world frame
    if world is None:
        world_frame, world_cam = frames_all[0], None
        world_desc = f"board pose of frame {world_frame!r}"
    elif world.startswith("frame:"):
        world_frame, world_cam = world[6:], None
        if world_frame not in frames_all:
            raise CameraError(f"world {world!r}: the board was not found in frame {world_frame!r} by any camera")
        world_desc = f"board pose of frame {world_frame!r}"
    else:
        if world not in names:
            raise CameraError(f"world {world!r}: not a camera ({names}) nor 'frame:<name>'")
        world_frame, world_cam = None, world
        world_desc = f"camera {world!r}"

    # breadth-first placement: cam poses T_cw (R, t), board poses T_wb (R, t)
    cam_pose, board_pose = {}, {}
    queue = deque()
    if world_cam is not None:
        cam_pose[world_cam] = (np.eye(3), np.zeros(3))
        queue.append(("cam", world_cam))
    else:
        board_pose[world_frame] = (np.eye(3), np.zeros(3))
        queue.append(("frame", world_frame))
    while queue:
        kind, key = queue.popleft()
        if kind == "cam":
            Rcw, tcw = cam_pose[key]
            for f, (Rcb, tcb) in per_cam[key]["poses"].items():
                if f not in board_pose:  # T_wb = T_cw^-1 T_cb
                    board_pose[f] = (Rcw.T @ Rcb, Rcw.T @ (tcb - tcw))
                    queue.append(("frame", f))
        else:
            Rwb, twb = board_pose[key]
            for n in names:
                if n not in cam_pose and key in per_cam[n]["poses"]:
                    Rcb, tcb = per_cam[n]["poses"][key]  # T_cw = T_cb T_wb^-1
                    Rcw = Rcb @ Rwb.T
                    cam_pose[n] = (Rcw, tcb - Rcw @ twb)
                    queue.append(("cam", n))
    lost = [n for n in names if n not in cam_pose]
    if lost:
        raise CameraError(f"camera(s) {lost} share no board view with the cameras linked to the world "
                          f"({world_desc}); take board images seen by them together with another camera")

    frames = [f for f in frames_all if f in board_pose]
    cam_idx = {n: i for i, n in enumerate(names)}
    fr_idx = {f: i for i, f in enumerate(frames)}
    obs = [(cam_idx[n], fr_idx[f]) for (n, f) in detections if n in cam_idx and f in fr_idx]
    obs.sort()
    M = board.n_corners
    uv = np.concatenate([detections[(names[c], frames[f])] for c, f in obs]).astype(np.float64)
    oc = np.repeat([c for c, _ in obs], M)
    of = np.repeat([f for _, f in obs], M)
    P = np.tile(board.object_points(), (len(obs), 1))

    intr0 = np.array([[per_cam[n]["K"][0, 0], per_cam[n]["K"][1, 1], per_cam[n]["K"][0, 2], per_cam[n]["K"][1, 2],
                       *per_cam[n]["dist"]] for n in names])
    ext0 = np.array([[*_rvec(cam_pose[n][0]), *cam_pose[n][1]] for n in names])
    brd0 = np.array([[*_rvec(board_pose[f][0]), *board_pose[f][1]] for f in frames])

    intr_free = [i for i in range(_N_INTR) if not (fix_k3 and i == 8)]
    cam_ext_free = [i for i, n in enumerate(names) if n != world_cam]
    board_free = [i for i, f in enumerate(frames) if f != world_frame]
    nI, nC, nB = len(intr_free), len(names), len(board_free)

    def unpack(x):
        intr, ext, brd = intr0.copy(), ext0.copy(), brd0.copy()
        o = 0
        intr[:, intr_free] = x[o:o + nC * nI].reshape(nC, nI)
        o += nC * nI
        ext[cam_ext_free] = x[o:o + 6 * len(cam_ext_free)].reshape(-1, 6)
        o += 6 * len(cam_ext_free)
        brd[board_free] = x[o:o + 6 * nB].reshape(-1, 6)
        return intr, ext, brd

    ext_col = {c: nC * nI + 6 * k for k, c in enumerate(cam_ext_free)}
    brd_col = {f: nC * nI + 6 * len(cam_ext_free) + 6 * k for k, f in enumerate(board_free)}

    def residual(x):
        return (_ba_project(*unpack(x), oc, of, P) - uv).ravel()

    def jacobian(x):
        _, d_intr, d_ext, d_brd = _ba_project(*unpack(x), oc, of, P, jac=True)
        J = np.zeros((len(uv), 2, x.size))
        for c in range(nC):
            m = oc == c
            J[m, :, c * nI:(c + 1) * nI] = d_intr[m][:, :, intr_free]
            if c in ext_col:
                J[m, :, ext_col[c]:ext_col[c] + 6] = d_ext[m]
        for f, col in brd_col.items():
            m = of == f
            J[m, :, col:col + 6] = d_brd[m]
        return J.reshape(2 * len(uv), x.size)

    x0 = np.concatenate([intr0[:, intr_free].ravel(), ext0[cam_ext_free].ravel(), brd0[board_free].ravel()])
    x = _levenberg_marquardt(residual, jacobian, x0, huber_px=huber_px) if refine else x0
    intr, ext, brd = unpack(x)
    err = np.linalg.norm(_ba_project(intr, ext, brd, oc, of, P) - uv, axis=1)

    cams = []
    for i, n in enumerate(names):
        fx, fy, cx, cy = intr[i, :4]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        cams.append(make_camera(K, _rodrigues(ext[i, :3]), ext[i, 3:], dist=intr[i, 4:9], name=n,
                                width=int(sizes[n][0]), height=int(sizes[n][1])))
    Rb = _rodrigues(brd[:, :3])
    return CalibrationResult(
        cameras=cams,
        board_poses={f: (Rb[i], brd[i, 3:].copy()) for i, f in enumerate(frames)},
        rms_px={n: float(np.sqrt(np.mean(err[oc == i] ** 2))) for i, n in enumerate(names)},
        max_px={n: float(err[oc == i].max()) for i, n in enumerate(names)},
        initial_rms_px={n: per_cam[n]["rms"] for n in names},
        n_views={n: len(per_cam[n]["poses"]) for n in names},
        world=world_desc, board=board)


def calibrate_folder(board_dir, board: Board | None = None, **kw) -> CalibrationResult:
    """Detect and calibrate from ``BOARD_DIR/<camera>/<frame>.png`` (see :func:`calibrate_rig`
    for the options)."""
    board = board or Board()
    names, _, sizes, det = detect_folder(board_dir, board)
    return calibrate_rig(det, sizes, board, camera_names=names, **kw)


# --------------------------------------------------------------------------- comparison


def align_worlds(est: Sequence[Camera], true: Sequence[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """The rigid transform ``X_est = A @ X_true + b`` between two calibrations of the same
    rig (rotation averaged over cameras, translation from the camera centres)."""
    M = sum(np.asarray(e.R, np.float64).T @ np.asarray(t.R, np.float64) for e, t in zip(est, true))
    U, _, Vt = np.linalg.svd(M)
    A = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    ce = np.array([np.asarray(c.center, np.float64) for c in est])
    ct = np.array([np.asarray(c.center, np.float64) for c in true])
    return A, (ce - ct @ A.T).mean(0)


def _axes_meeting_point(cams: Sequence[Camera]) -> np.ndarray:
    """The point nearest (least squares) to all cameras' optical axes: the rig's focus."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cams:
        d = np.asarray(c.R, np.float64)[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ np.asarray(c.center, np.float64)
    return np.linalg.lstsq(A, b, rcond=None)[0]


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
        workspace = (_axes_meeting_point(true), 200.0)
    c0, size = np.asarray(workspace[0], np.float64), float(workspace[1])
    g = np.linspace(-size / 2, size / 2, 9)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + c0
    out = {}
    for e, t in zip(est, true):
        Ke, Kt = np.asarray(e.K, np.float64), np.asarray(t.K, np.float64)
        Re, Rt = np.asarray(e.R, np.float64), np.asarray(t.R, np.float64)
        ang = math.degrees(np.linalg.norm(_rvec(Re @ (Rt @ A.T).T)))
        ct = A @ np.asarray(t.center, np.float64) + b
        uv_t, _ = cv2.projectPoints(grid, _rvec(Rt), np.asarray(t.t, np.float64), Kt, np.asarray(t.dist, np.float64))
        uv_e, _ = cv2.projectPoints(grid @ A.T + b, _rvec(Re), np.asarray(e.t, np.float64), Ke,
                                    np.asarray(e.dist, np.float64))
        d = np.linalg.norm(uv_e.reshape(-1, 2) - uv_t.reshape(-1, 2), axis=1)
        out[e.name] = {"focal_rel": float(max(abs(Ke[0, 0] / Kt[0, 0] - 1), abs(Ke[1, 1] / Kt[1, 1] - 1))),
                       "pp_px": float(np.hypot(*(Ke[:2, 2] - Kt[:2, 2]))),
                       "rot_deg": ang, "trans_mm": float(np.linalg.norm(np.asarray(e.center, np.float64) - ct)),
                       "proj_px": float(d.max()), "proj_rms_px": float(np.sqrt(np.mean(d * d))),
                       "dist_est": np.asarray(e.dist, np.float64).tolist(),
                       "dist_true": np.asarray(t.dist, np.float64).tolist()}
    return out


# --------------------------------------------------------------------------- synthetic boards


def _board_outline(board: Board, margin: float) -> np.ndarray:
    """Points along the edge of the printed board (squares + margin), board frame, (n, 3)."""
    s = board.square
    lo, hx, hy = -(1 + margin) * s, (board.cols + margin) * s, (board.rows + margin) * s
    t = np.linspace(0, 1, 64)
    edges = [np.stack([lo + (hx - lo) * t, np.full_like(t, lo)], 1), np.stack([lo + (hx - lo) * t, np.full_like(t, hy)], 1),
             np.stack([np.full_like(t, lo), lo + (hy - lo) * t], 1), np.stack([np.full_like(t, hx), lo + (hy - lo) * t], 1)]
    xy = np.concatenate(edges)
    return np.concatenate([xy, np.zeros((len(xy), 1))], 1)


def _board_bbox(cam: Camera, Rcb, tcb, outline, pad: int = 3):
    """Pixel rows/cols ``(r0, r1, c0, c1)`` that the board can cover; the whole image when
    part of it is behind the camera."""
    Xc = outline @ Rcb.T + tcb
    if np.any(Xc[:, 2] <= 1e-3):
        return 0, cam.height, 0, cam.width
    uv, _ = cv2.projectPoints(Xc, np.zeros(3), np.zeros(3), np.asarray(cam.K, np.float64),
                              np.asarray(cam.dist, np.float64))
    uv = uv.reshape(-1, 2)
    c0, r0 = np.floor(uv.min(0)).astype(int) - pad
    c1, r1 = np.ceil(uv.max(0)).astype(int) + pad + 1
    return max(r0, 0), min(r1, cam.height), max(c0, 0), min(c1, cam.width)


def render_board_images(cameras: Sequence[Camera], board_poses: Sequence[tuple], board: Board | None = None, *,
                        ss: int = 3, margin: float = 0.75, blur: float = 0.6, noise: float = 2.0,
                        background: float = 100.0, back: float = 150.0, seed: int = 0) -> list[np.ndarray]:
    """Grey images of a checkerboard seen by ``cameras``, distortion included.

    ``board_poses``: ``[(R, t)]`` board -> world (mm). Returns, per camera, an array
    ``(len(board_poses), H, W)`` uint8. Each pixel is supersampled ``ss`` x ``ss`` times: the
    sample's ray comes from inverting the camera's distortion (Newton, exact to ~1e-12) and
    meets the board plane, whose pattern (squares, a white ``margin`` in squares around them)
    is evaluated exactly there; black is 20, white 235, a board seen from behind is ``back``,
    the rest ``background``. Then a Gaussian blur of ``blur`` px and noise of std ``noise``.
    """
    board = board or Board()
    rng = np.random.default_rng(seed)
    s = board.square
    lo, hi_x, hi_y = -(1 + margin) * s, (board.cols + margin) * s, (board.rows + margin) * s
    out = []
    for cam in cameras:
        Rcw, tcw = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
        W, H = cam.width, cam.height
        rays = _camera_rays(cam, ss).astype(np.float32)  # float32: ~1e-4 px, twice as fast
        imgs = np.empty((len(board_poses), H, W), np.uint8)
        outline = _board_outline(board, margin)
        for k, (Rwb, twb) in enumerate(board_poses):
            Rcb = Rcw @ np.asarray(Rwb, np.float64)
            tcb = Rcw @ np.asarray(twb, np.float64) + tcw
            o = -Rcb.T @ tcb  # camera centre in the board frame
            img = np.full((H, W), float(background))
            r0, r1, c0, c1 = _board_bbox(cam, Rcb, tcb, outline)
            if r1 > r0 and c1 > c0:  # only the pixels the board can cover
                d = rays[r0 * ss:r1 * ss, c0 * ss:c1 * ss] @ Rcb.astype(np.float32)  # rows: Rcb^T r, board frame
                o = o.astype(np.float32)
                with np.errstate(divide="ignore", invalid="ignore"):
                    lam = -o[2] / d[..., 2]
                X, Y = o[0] + lam * d[..., 0], o[1] + lam * d[..., 1]
                on = (lam > 0) & (X >= lo) & (X <= hi_x) & (Y >= lo) & (Y <= hi_y)
                if o[2] > 0:  # the camera is behind the board: its back is plain
                    val = back
                else:
                    i = np.floor(np.clip(X, lo, hi_x) * np.float32(1 / s)).astype(np.int32)
                    j = np.floor(np.clip(Y, lo, hi_y) * np.float32(1 / s)).astype(np.int32)
                    in_sq = (i >= -1) & (i <= board.cols - 1) & (j >= -1) & (j <= board.rows - 1)
                    val = np.where(in_sq & (((i + j) & 1) == 0), np.float32(20), np.float32(235))
                patch = np.where(on, val, np.float32(background))
                img[r0:r1, c0:c1] = patch.reshape(r1 - r0, ss, c1 - c0, ss).mean(axis=(1, 3))
            if blur > 0:
                img = cv2.GaussianBlur(img, (0, 0), blur)
            img = img + rng.normal(0.0, noise, img.shape)
            imgs[k] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        out.append(imgs)
    return out


def _rot_about(axis, angle):
    axis = np.asarray(axis, np.float64)
    return _rodrigues(axis / np.linalg.norm(axis) * angle)


def example_board_poses(cameras: Sequence[Camera], n: int, board: Board | None = None, *, seed: int = 0,
                        center=(0.0, 0.0, 0.0), spread_mm: float = 60.0, tilt_deg: float = 15.0) -> list[tuple]:
    """``n`` board poses ``(R, t)`` board -> world near ``center``, each turned toward a
    subset of the cameras (one, two or three of them in turn, so that every camera is linked
    to the others), tilted at random by up to ``tilt_deg`` and spun about its normal."""
    board = board or Board()
    rng = np.random.default_rng(seed)
    c0 = np.asarray(center, np.float64)
    dirs = [(np.asarray(c.center, np.float64) - c0) / np.linalg.norm(np.asarray(c.center, np.float64) - c0)
            for c in cameras]
    m = len(cameras)
    # every pair first (links the rig), then single cameras (intrinsics), then triples
    subsets = [(i, j) for i in range(m) for j in range(i + 1, m)] + [(i,) for i in range(m)]
    subsets += [(i, (i + 1) % m, (i + 2) % m) for i in range(m) if m > 2]
    poses = []
    for k in range(n):
        sub = subsets[k % len(subsets)]
        view = sum(dirs[i] for i in sub)
        view /= np.linalg.norm(view)
        z = -view  # board Z points away from the cameras that should see its face
        tmp = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        xb = np.cross(tmp, z)
        xb /= np.linalg.norm(xb)
        R = np.stack([xb, np.cross(z, xb), z], axis=1)
        R = _rot_about(z, rng.uniform(-math.pi, math.pi)) @ R
        tilt_axis = np.cross(z, rng.normal(size=3))
        R = _rot_about(tilt_axis, math.radians(rng.uniform(0, tilt_deg))) @ R
        mid = c0 + rng.uniform(-spread_mm, spread_mm, 3)
        poses.append((R, mid - R @ board.center))
    return poses


def _example_cameras(rig_name: str, seed: int) -> list[Camera]:
    """A rig with plausible, distinct intrinsics and lens distortion per camera."""
    rng = np.random.default_rng(seed)
    cams = []
    for c in rig(rig_name):
        K = np.asarray(c.K, np.float64).copy()
        K[0, 0] *= rng.uniform(0.97, 1.03)
        K[1, 1] = K[0, 0] * rng.uniform(0.998, 1.002)
        K[:2, 2] += rng.uniform(-8, 8, 2)
        dist = [rng.uniform(-0.25, 0.05), rng.uniform(-0.05, 0.15), rng.uniform(-1e-3, 1e-3),
                rng.uniform(-1e-3, 1e-3), 0.0]
        cams.append(make_camera(K, c.R, c.t, dist=dist, name=c.name, width=c.width, height=c.height))
    return cams


def make_example(out_dir, *, rig_name: str = "4view", n_poses: int = 16, board: Board | None = None,
                 seed: int = 0, **render_kw) -> dict:
    """Write a synthetic calibration example: ``out_dir/board/<camera>/<frame>.png`` and the
    cameras they were rendered with, ``out_dir/true_cameras.json``, expressed in the world of
    the first board pose (the calibration's default world). Returns the paths."""
    from . import files as io

    board = board or Board()
    out = Path(out_dir)
    cams = _example_cameras(rig_name, seed)
    poses = example_board_poses(cams, n_poses, board, seed=seed)
    # re-express the truth in the first board pose: X_b0 = R0^T (X_w - t0)
    R0, t0 = poses[0]
    true_b0 = [make_camera(c.K, np.asarray(c.R, np.float64) @ R0, np.asarray(c.R, np.float64) @ t0 + np.asarray(c.t, np.float64),
                           dist=c.dist, name=c.name, width=c.width, height=c.height) for c in cams]
    imgs = render_board_images(cams, poses, board, seed=seed, **render_kw)
    for cam, stack in zip(cams, imgs):
        for k, img in enumerate(stack):
            io.write_image_atomic(out / "board" / cam.name / f"{k:04d}.png", img)
    io.write_json_atomic(out / "true_cameras.json", {"units": "mm", "cameras": cameras_to_dicts(true_b0)})
    return {"board_dir": out / "board", "true_cameras": out / "true_cameras.json"}


# --------------------------------------------------------------------------- CLI


def _parser():
    p = argparse.ArgumentParser(prog="python -m jaxhand.calibrate",
                                description="Calibrate a camera rig from checkerboard images "
                                            "(BOARD_DIR/<camera>/<frame>.png) and write cameras.json.")
    p.add_argument("board_dir", nargs="?", help="folder with one sub-folder of board images per camera")
    p.add_argument("--out", help="where to write cameras.json (capture format)")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=float, default=25.0, help="square size in mm (default 25)")
    p.add_argument("--world", default=None,
                   help="world frame: a camera name, or frame:<name> for that frame's board pose "
                        "(default: the board's first pose)")
    p.add_argument("--free-k3", action="store_true", help="also estimate k3 (wide-angle lenses)")
    p.add_argument("--no-refine", action="store_true", help="skip the joint bundle adjustment")
    p.add_argument("--workspace", type=float, metavar="SIZE",
                   help="also write a workspace cube of SIZE mm centred where the optical axes meet")
    p.add_argument("--truth", help="cameras.json to compare with (e.g. the example's true_cameras.json), "
                                   "in the same world frame unless --align")
    p.add_argument("--align", action="store_true",
                   help="with --truth: match the two worlds by a rigid fit of the camera poses first")
    p.add_argument("--make-example", metavar="DIR", help="write synthetic board images of a rig to DIR and exit")
    p.add_argument("--rig", default="4view", help="rig of the example (3view, 4view, ringN; default 4view)")
    p.add_argument("--poses", type=int, default=16, help="board poses in the example (default 16)")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from . import files as io
    from .errors import JaxhandError

    try:
        board = Board.parse(args.board, args.square)
        if args.make_example:
            paths = make_example(args.make_example, rig_name=args.rig, n_poses=args.poses, board=board, seed=args.seed)
            print(f"wrote board images to {paths['board_dir']} and the true cameras to {paths['true_cameras']}")
            print(f"calibrate them with:\n  python -m jaxhand.calibrate {paths['board_dir']} "
                  f"--out {Path(args.make_example) / 'cameras.json'} --board {args.board} --square {args.square:g} "
                  f"--truth {paths['true_cameras']}")
            return 0
        if not args.board_dir or not args.out:
            _parser().error("BOARD_DIR and --out are required (or use --make-example DIR)")
        res = calibrate_folder(args.board_dir, board, world=args.world, fix_k3=not args.free_k3,
                               refine=not args.no_refine)
        doc = {"units": "mm", "cameras": cameras_to_dicts(res.cameras)}
        if args.workspace is not None:
            if not args.workspace > 0:
                raise CameraError(f"--workspace must be > 0 mm, got {args.workspace}")
            doc["workspace"] = {"center": _axes_meeting_point(res.cameras).tolist(), "size": float(args.workspace)}
        io.write_json_atomic(args.out, doc)
        print(res.report())
        print(f"wrote {args.out}")
        if args.truth:
            true = cameras_from_dicts(io.read_json(args.truth, what="truth cameras file").get("cameras"),
                                      source=args.truth)
            by_name = {c.name: c for c in true}
            missing = [c.name for c in res.cameras if c.name not in by_name]
            if missing:
                raise CameraError(f"{args.truth}: no camera(s) {missing}")
            cmp = compare_cameras(res.cameras, [by_name[c.name] for c in res.cameras], align=args.align)
            how = "worlds matched by a rigid fit" if args.align else "same world frame"
            print(f"{'camera':<12} {'focal %':>8} {'pp px':>7} {'rot deg':>8} {'pos mm':>7} {'proj px':>8}"
                  f"  (vs {args.truth}, {how}; proj: max over a 200 mm cube where the axes meet)")
            for n, d in cmp.items():
                print(f"{n:<12} {100 * d['focal_rel']:>8.3f} {d['pp_px']:>7.2f} {d['rot_deg']:>8.3f} "
                      f"{d['trans_mm']:>7.2f} {d['proj_px']:>8.3f}")
        return 0
    except JaxhandError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
