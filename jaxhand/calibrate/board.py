"""The checkerboard and its detection: :class:`Board` (size, square, corner positions in
the board frame), :func:`detect_corners` (one image) and :func:`detect_folder` (a folder
per camera).

What it holds: the board's geometry and everything between an image and its corners in
the canonical order that every camera shares. What it does not hold: what is done with the
corners (calibration: :mod:`jaxhand.calibrate.rig`; the bundle adjustment:
:mod:`jaxhand.calibrate.bundle`) nor the synthetic renderer
(:mod:`jaxhand.calibrate.synthetic`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

from ..errors import CameraError, CaptureError
from ..files import list_images, natural_key, read_image

__all__ = ["Board", "detect_corners", "detect_folder"]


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
    return np.asarray([float(cv2.getRectSubPix(gray, (3, 3), (float(x), float(y))).mean()) for x, y in pts])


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
    root = Path(board_dir)
    if not root.is_dir():
        raise CaptureError(f"{root}: board image folder not found")
    folders = sorted((p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")),
                     key=lambda p: natural_key(p.name))
    if not folders:
        raise CaptureError(f"{root}: no camera folders; expected {root}/<camera>/<frame>.png")
    names, sizes, detections, frames = [], {}, {}, set()
    for d in folders:
        images = list_images(d, where=f"{d} (camera {d.name!r})")
        if not images:
            raise CaptureError(f"{d} (camera {d.name!r}): no images")
        names.append(d.name)
        for frame, p in images.items():
            img = read_image(p)
            size = (img.shape[1], img.shape[0])
            if sizes.setdefault(d.name, size) != size:
                raise CaptureError(f"{p}: image is {size[0]}x{size[1]}, other images of camera {d.name!r} are "
                                   f"{sizes[d.name][0]}x{sizes[d.name][1]}")
            frames.add(frame)
            c = detect_corners(img, board, where=str(p))
            if c is not None:
                detections[(d.name, frame)] = c
    return names, sorted(frames, key=natural_key), sizes, detections
