"""Rig calibration from checkerboard images: every camera's intrinsics and distortion, and
all cameras' extrinsics in one world frame, refined jointly; plus a synthetic board
renderer.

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
4. Bundle adjustment (``scipy.optimize.least_squares`` with an analytic Jacobian, Huber
   loss): every camera's ``fx, fy, cx, cy, k1, k2, p1, p2 (, k3)`` and pose and every board
   pose at once, minimising the reprojection error of all corners in all cameras. Chained
   stereo pairs would leave each link's error in the chain; the joint solve spreads it and
   uses every view in which two or more cameras saw the board.

Run ``python -m jaxhand.calibrate BOARD_DIR --out cameras.json [--board 9x6 --square 25]``,
or ``python -m jaxhand.calibrate --make-example DIR`` for a synthetic worked example.
Lengths are mm (the square size sets the scale), angles radians in code.

The modules, one concern each: :mod:`~jaxhand.calibrate.board` (the board, corner
detection), :mod:`~jaxhand.calibrate.bundle` (the bundle adjustment),
:mod:`~jaxhand.calibrate.rig` (the calibration), :mod:`~jaxhand.calibrate.compare` (against
a true rig), :mod:`~jaxhand.calibrate.synthetic` (rendered boards, the worked example),
:mod:`~jaxhand.calibrate.cli` (the command). This package only re-exports their public
names.
"""

from .board import Board, detect_corners, detect_folder
from .bundle import Corners, bundle_adjust, huber_scale, project_corners, project_corners_jacobian
from .cli import main
from .compare import align_worlds, axes_meeting_point, compare_cameras
from .rig import CalibrationResult, calibrate_folder, calibrate_rig
from .synthetic import example_board_poses, example_cameras, make_example, render_board_images

__all__ = [
    "Board",
    "CalibrationResult",
    "detect_corners",
    "detect_folder",
    "calibrate_rig",
    "calibrate_folder",
    "render_board_images",
    "example_board_poses",
    "example_cameras",
    "make_example",
    "compare_cameras",
    "align_worlds",
    "axes_meeting_point",
    "Corners",
    "project_corners",
    "project_corners_jacobian",
    "huber_scale",
    "bundle_adjust",
    "main",
]
