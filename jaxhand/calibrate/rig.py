"""Rig calibration from corner detections: :func:`calibrate_rig` (and
:func:`calibrate_folder`, detection included) and what they return,
:class:`CalibrationResult`.

The steps, one function each: every camera alone by ``cv2.calibrateCamera`` (K,
distortion, the board pose in each of its views); the choice of the world frame; a
breadth-first walk over the camera <-> frame graph that places every camera and every
board pose in that world; the corners as observations; the joint refinement
(:func:`jaxhand.calibrate.bundle.bundle_adjust`); the cameras and error statistics.

What it does not hold: the board and its detection (:mod:`jaxhand.calibrate.board`), the
solver (:mod:`jaxhand.calibrate.bundle`), the comparison with a true rig
(:mod:`jaxhand.calibrate.compare`), synthetic images (:mod:`jaxhand.calibrate.synthetic`)
or the command line (:mod:`jaxhand.calibrate.cli`).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Mapping, Sequence

import cv2
import numpy as np

from ..camera import make_camera
from ..errors import CameraError
from ..files import natural_key
from ..geometry import matrix_to_rotvec, rotvecs_to_matrices_np
from .board import Board, detect_folder
from .bundle import INTRINSICS, Corners, bundle_adjust, project_corners

__all__ = ["CalibrationResult", "calibrate_rig", "calibrate_folder"]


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


def _calibrate_camera(name, detections, frames, size, board: Board, *, fix_k3: bool, min_views: int) -> dict:
    """``cv2.calibrateCamera`` from every view of camera ``name``: ``{"K", "dist" (5,),
    "rms", "poses": {frame: (R, t) board -> camera}}``."""
    fr = [f for f in frames if (name, f) in detections]
    if not fr:
        raise CameraError(f"camera {name!r} never sees the board (found in 0 of its images); "
                          "take board images that this camera sees")
    if len(fr) < min_views:
        raise CameraError(f"camera {name!r} sees the board in only {len(fr)} image(s) {fr}; at least {min_views} "
                          "(better 10+) with the board tilted in different directions are needed for its intrinsics")
    if size is None:
        raise CameraError(f"camera {name!r}: no image size (width, height) given")
    obj = board.object_points().astype(np.float32)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj] * len(fr), [detections[(name, f)].astype(np.float32).reshape(-1, 1, 2) for f in fr],
        tuple(int(v) for v in size), None, None, flags=cv2.CALIB_FIX_K3 if fix_k3 else 0,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10))
    poses = {f: (rotvecs_to_matrices_np(np.ravel(rv)), np.ravel(tv)) for f, rv, tv in zip(fr, rvecs, tvecs)}
    return {"K": K, "dist": np.ravel(dist)[:5], "rms": float(rms), "poses": poses}


def _world(world: str | None, names: Sequence[str], frames: Sequence[str]):
    """``(world_frame, world_cam, description)``: exactly one of the first two is None."""
    if world is None:
        return frames[0], None, f"board pose of frame {frames[0]!r}"
    if world.startswith("frame:"):
        frame = world[6:]
        if frame not in frames:
            raise CameraError(f"world {world!r}: the board was not found in frame {frame!r} by any camera")
        return frame, None, f"board pose of frame {frame!r}"
    if world not in names:
        raise CameraError(f"world {world!r}: not a camera ({names}) nor 'frame:<name>'")
    return None, world, f"camera {world!r}"


def _place(per_cam: Mapping[str, dict], names: Sequence[str], world_frame, world_cam, world_desc: str):
    """Camera poses ``{name: (R, t)}`` world -> camera and board poses ``{frame: (R, t)}``
    board -> world, by a breadth-first walk from the world over shared board views."""
    cam_pose, board_pose = {}, {}
    if world_cam is not None:
        cam_pose[world_cam] = (np.eye(3), np.zeros(3))
        queue = deque([("cam", world_cam)])
    else:
        board_pose[world_frame] = (np.eye(3), np.zeros(3))
        queue = deque([("frame", world_frame)])
    while queue:
        kind, key = queue.popleft()
        if kind == "cam":
            Rcw, tcw = cam_pose[key]
            for f, (Rcb, tcb) in per_cam[key]["poses"].items():
                if f not in board_pose:  # T_wb = T_cw^-1 T_cb
                    board_pose[f] = (Rcw.T @ Rcb, Rcw.T @ (tcb - tcw))
                    queue.append(("frame", f))
            continue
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
    return cam_pose, board_pose


def _corners(detections, names: Sequence[str], frames: Sequence[str], board: Board) -> Corners:
    """Every detected corner of the placed frames, ordered by (camera, frame)."""
    cam_idx = {n: i for i, n in enumerate(names)}
    fr_idx = {f: i for i, f in enumerate(frames)}
    obs = sorted((cam_idx[n], fr_idx[f]) for (n, f) in detections if n in cam_idx and f in fr_idx)
    M = board.n_corners
    return Corners(cam=np.repeat([c for c, _ in obs], M), frame=np.repeat([f for _, f in obs], M),
                   points=np.tile(board.object_points(), (len(obs), 1)),
                   uv=np.concatenate([detections[(names[c], frames[f])] for c, f in obs]).astype(np.float64))


def _start(per_cam, cam_pose, board_pose, names, frames):
    """Starting parameters ``intr`` (C, 9), ``ext`` (C, 6), ``brd`` (F, 6) of the bundle
    adjustment (layout: :mod:`jaxhand.calibrate.bundle`)."""
    fx_fy_cx_cy = ([0, 1, 0, 1], [0, 1, 2, 2])
    intr = np.array([[*per_cam[n]["K"][fx_fy_cx_cy], *per_cam[n]["dist"]] for n in names])
    ext = np.array([[*matrix_to_rotvec(cam_pose[n][0]), *cam_pose[n][1]] for n in names])
    brd = np.array([[*matrix_to_rotvec(board_pose[f][0]), *board_pose[f][1]] for f in frames])
    return intr, ext, brd


def _result(intr, ext, brd, corners: Corners, per_cam, names, frames, sizes, world_desc, board) -> CalibrationResult:
    err = np.linalg.norm(project_corners(intr, ext, brd, corners.cam, corners.frame, corners.points) - corners.uv,
                         axis=1)
    cams = []
    for i, n in enumerate(names):
        fx, fy, cx, cy = intr[i, :4]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        cams.append(make_camera(K, rotvecs_to_matrices_np(ext[i, :3]), ext[i, 3:], dist=intr[i, 4:9], name=n,
                                width=int(sizes[n][0]), height=int(sizes[n][1])))
    Rb = rotvecs_to_matrices_np(brd[:, :3])
    return CalibrationResult(
        cameras=cams,
        board_poses={f: (Rb[i], brd[i, 3:].copy()) for i, f in enumerate(frames)},
        rms_px={n: float(np.sqrt(np.mean(err[corners.cam == i] ** 2))) for i, n in enumerate(names)},
        max_px={n: float(err[corners.cam == i].max()) for i, n in enumerate(names)},
        initial_rms_px={n: per_cam[n]["rms"] for n in names},
        n_views={n: len(per_cam[n]["poses"]) for n in names},
        world=world_desc, board=board)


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
    with a Huber loss on each pixel coordinate of a corner's reprojection error beyond
    ``huber_px`` (None: plain least squares).
    Raises :class:`CameraError` for a camera that never sees the board (or sees it in fewer
    than ``min_views`` images) and for a camera linked to the world by no shared board view.
    """
    names = list(camera_names) if camera_names is not None else sorted(sizes, key=natural_key)
    if not detections:
        raise CameraError(f"the board ({board.cols}x{board.rows} inner corners) was not found in any image of "
                          f"cameras {names}; check --board (inner corners, not squares), focus and lighting")
    frames_all = sorted({f for _, f in detections}, key=natural_key)
    per_cam = {n: _calibrate_camera(n, detections, frames_all, sizes.get(n), board, fix_k3=fix_k3,
                                    min_views=min_views) for n in names}
    world_frame, world_cam, world_desc = _world(world, names, frames_all)
    cam_pose, board_pose = _place(per_cam, names, world_frame, world_cam, world_desc)
    frames = [f for f in frames_all if f in board_pose]
    corners = _corners(detections, names, frames, board)
    params = _start(per_cam, cam_pose, board_pose, names, frames)
    if refine:
        params = bundle_adjust(*params, corners, free_intr=[not (fix_k3 and k == "k3") for k in INTRINSICS],
                               free_cams=[n != world_cam for n in names],
                               free_boards=[f != world_frame for f in frames], huber_px=huber_px)
    return _result(*params, corners, per_cam, names, frames, sizes, world_desc, board)


def calibrate_folder(board_dir, board: Board | None = None, **kw) -> CalibrationResult:
    """Detect and calibrate from ``BOARD_DIR/<camera>/<frame>.png`` (see :func:`calibrate_rig`
    for the options)."""
    board = board or Board()
    names, _, sizes, det = detect_folder(board_dir, board)
    return calibrate_rig(det, sizes, board, camera_names=names, **kw)
