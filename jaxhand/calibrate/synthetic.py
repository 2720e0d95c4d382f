"""Synthetic calibration data: checkerboard images rendered through known, distorted
cameras (:func:`render_board_images`), board poses that link every camera of a rig
(:func:`example_board_poses`), a rig with distinct lenses (:func:`example_cameras`) and a
whole worked example on disk (:func:`make_example`).

What it does not hold: detection (:mod:`jaxhand.calibrate.board`) or calibration
(:mod:`jaxhand.calibrate.rig`); the images are what a real rig would give them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..camera import Camera, cameras_to_dicts, make_camera, rig
from ..files import write_image_atomic, write_json_atomic
from ..geometry import rotation_about, undistort
from .board import Board

__all__ = ["render_board_images", "example_board_poses", "example_cameras", "make_example"]


def _camera_rays(cam: Camera, ss: int) -> np.ndarray:
    """Normalised rays ``(H*ss, W*ss, 3)`` (z = 1) through ``ss`` x ``ss`` sub-pixel samples of
    every pixel, distortion inverted: exactly (Newton) at the pixel centres, then to the
    samples by the first-order expansion of the inverse (error ~1e-5 px for ordinary lenses)."""
    K, dist = np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64)
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    yn = (v - K[1, 2]) / K[1, 1]
    xn = (u - K[0, 2] - K[0, 1] * yn) / K[0, 0]
    x, y, (j11, j12, j22) = undistort(xn, yn, dist, jacobian=True)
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


def _board_patch(rays, Rcb, tcb, board: Board, margin: float, background: float, back: float) -> np.ndarray:
    """The grey value of every ray ``(h, w, 3)`` (camera frame, float32): the board pattern
    where the ray meets the printed board, ``back`` where it meets the board from behind,
    ``background`` elsewhere."""
    s = board.square
    lo, hi_x, hi_y = -(1 + margin) * s, (board.cols + margin) * s, (board.rows + margin) * s
    d = rays @ Rcb.astype(np.float32)  # rows: Rcb^T r, the rays in the board frame
    o = (-Rcb.T @ tcb).astype(np.float32)  # the camera centre in the board frame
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
    return np.where(on, val, np.float32(background))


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
    outline = _board_outline(board, margin)
    out = []
    for cam in cameras:
        Rcw, tcw = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
        rays = _camera_rays(cam, ss).astype(np.float32)  # float32: ~1e-4 px, twice as fast
        imgs = np.empty((len(board_poses), cam.height, cam.width), np.uint8)
        for k, (Rwb, twb) in enumerate(board_poses):
            Rcb = Rcw @ np.asarray(Rwb, np.float64)
            tcb = Rcw @ np.asarray(twb, np.float64) + tcw
            img = np.full((cam.height, cam.width), float(background))
            r0, r1, c0, c1 = _board_bbox(cam, Rcb, tcb, outline)
            if r1 > r0 and c1 > c0:  # only the pixels the board can cover
                patch = _board_patch(rays[r0 * ss:r1 * ss, c0 * ss:c1 * ss], Rcb, tcb, board, margin, background, back)
                img[r0:r1, c0:c1] = patch.reshape(r1 - r0, ss, c1 - c0, ss).mean(axis=(1, 3))
            if blur > 0:
                img = cv2.GaussianBlur(img, (0, 0), blur)
            img = img + rng.normal(0.0, noise, img.shape)
            imgs[k] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        out.append(imgs)
    return out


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
        R = rotation_about(z, rng.uniform(-math.pi, math.pi)) @ R
        tilt_axis = np.cross(z, rng.normal(size=3))
        R = rotation_about(tilt_axis, math.radians(rng.uniform(0, tilt_deg))) @ R
        mid = c0 + rng.uniform(-spread_mm, spread_mm, 3)
        poses.append((R, mid - R @ board.center))
    return poses


def example_cameras(rig_name: str, seed: int) -> list[Camera]:
    """The cameras of rig preset ``rig_name`` (:func:`jaxhand.camera.rig`), each with its
    own plausible focal length (within 3 %), principal point (within 8 px) and lens
    distortion, drawn from ``seed``."""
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
    board = board or Board()
    out = Path(out_dir)
    cams = example_cameras(rig_name, seed)
    poses = example_board_poses(cams, n_poses, board, seed=seed)
    # re-express the truth in the first board pose: X_b0 = R0^T (X_w - t0)
    R0, t0 = poses[0]
    true_b0 = [make_camera(c.K, np.asarray(c.R, np.float64) @ R0, np.asarray(c.R, np.float64) @ t0 + np.asarray(c.t, np.float64),
                           dist=c.dist, name=c.name, width=c.width, height=c.height) for c in cams]
    imgs = render_board_images(cams, poses, board, seed=seed, **render_kw)
    for cam, stack in zip(cams, imgs):
        for k, img in enumerate(stack):
            write_image_atomic(out / "board" / cam.name / f"{k:04d}.png", img)
    write_json_atomic(out / "true_cameras.json", {"units": "mm", "cameras": cameras_to_dicts(true_b0)})
    return {"board_dir": out / "board", "true_cameras": out / "true_cameras.json"}
