"""The carve's checks and their error messages: inputs before the core runs, views against
the workspace, and the result after it (overflow, no common volume).

What it holds: :func:`workspace_bounds`, :func:`check_inputs` (masks, cameras, level),
:func:`check_empty` (an empty mask), :func:`check_views` (a camera that does not see the
workspace, has part of it behind, or sees hand pixels outside its projection) and
:func:`check_result`. Each raises :class:`~jaxhand.errors.SilhouetteError` (the masks) or
:class:`~jaxhand.errors.CarveError` (everything else) naming the camera, the frame, the
level. What it does not hold: computing what they check (:mod:`jaxhand.carve.rig`,
:mod:`jaxhand.carve.core`).
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import WORKSPACE_CENTER, WORKSPACE_SIZE_MM, Camera
from ..errors import CarveError, OctreeOverflowError, SilhouetteError
from .capacity import suggest_capacity
from .voxels import GRAY, MAX_LEVEL, count_colours

__all__ = ["workspace_bounds", "check_inputs", "check_empty", "check_views", "check_result"]


def workspace_bounds(center=WORKSPACE_CENTER, size=WORKSPACE_SIZE_MM) -> tuple[np.ndarray, float]:
    """``(origin (3,), size)``: the minimum corner and edge (mm) of a workspace cube, checked."""
    c = np.asarray(center, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise CarveError(f"workspace center must be 3 finite numbers (mm), got {center!r}")
    s = float(size)
    if not math.isfinite(s) or s <= 0:
        raise CarveError(f"workspace size must be a finite edge > 0 mm, got {size!r}")
    return c - s / 2, s


def _check_cameras(cameras, level):
    if isinstance(cameras, Camera):
        raise CarveError("cameras: pass a list of Camera (one per view), not one Camera")
    cameras = list(cameras)
    if not cameras or not all(isinstance(c, Camera) for c in cameras):
        raise CarveError("cameras: expected a non-empty list of jaxhand Camera")
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 1 <= level <= MAX_LEVEL:
        raise CarveError(f"level must be an integer in 1..{MAX_LEVEL}, got {level!r}")
    return cameras


def check_inputs(masks, cameras, level, batched: bool):
    """``(masks as NumPy, cameras as a list, level as int, H, W)`` after checking that
    ``masks`` is ``(N, H, W)`` (``(B, N, H, W)`` when ``batched``), boolean or numeric and
    finite, one view per camera, each camera ``W x H``, and ``level`` in 1..MAX_LEVEL."""
    cameras = _check_cameras(cameras, level)
    m = np.asarray(masks)
    want = 4 if batched else 3
    if m.ndim != want:
        what = "(B, N, H, W)" if batched else "(N, H, W)"
        raise SilhouetteError(f"masks: expected shape {what}, got {m.shape}")
    n, H, W = m.shape[-3:]
    if n != len(cameras):
        raise SilhouetteError(f"masks: {n} views but {len(cameras)} cameras")
    for c in cameras:
        if (c.width, c.height) != (W, H):
            raise SilhouetteError(f"masks: images are {W}x{H} but camera {c.name!r} is {c.width}x{c.height}")
    if m.dtype.kind not in "biuf":
        raise SilhouetteError(f"masks: dtype {m.dtype} is not boolean or numeric")
    if m.dtype.kind == "f" and not np.all(np.isfinite(m)):
        bad = np.argwhere(~np.isfinite(m).reshape(-1, n, H * W).all(-1))[0]
        raise SilhouetteError(f"masks: NaN or inf in view {cameras[bad[-1]].name!r}"
                              + (f" of frame {bad[0]}" if batched else ""))
    return m, cameras, int(level), H, W


def _ws_text(origin, size):
    return f"workspace (centre {np.round(origin + size / 2, 1).tolist()} mm, edge {size:g} mm)"


def check_views(diag, cameras, origin, size, where=""):
    """Raise :class:`CarveError` for a camera that has part of the workspace behind it,
    does not see it, or sees hand pixels outside its projection; ``diag`` from
    :func:`jaxhand.carve.rig.root_diag`, ``where`` a prefix (``"frame 3: "``)."""
    for v, cam in enumerate(cameras):
        total, outside, seen, front = (int(x) for x in diag[v])
        if not front:
            d = float(np.linalg.norm(np.asarray(cam.center, np.float64) - (origin + size / 2)))
            units = (f" (the camera is {d:.3g} mm from the workspace centre: are its translations in metres? "
                     "jaxhand's lengths are mm)") if d < size / 10 else ""
            raise CarveError(f"{where}camera {cam.name!r}: part of the {_ws_text(origin, size)} is behind or "
                             f"at the camera{units}; shrink or move the workspace")
        if seen == 0:
            raise CarveError(f"{where}camera {cam.name!r} does not see the {_ws_text(origin, size)}")
        if outside > 0:
            raise CarveError(f"{where}camera {cam.name!r}: {outside} of {total} hand pixels lie outside the "
                             f"projection of the {_ws_text(origin, size)}: the workspace does not contain the hand")


def check_result(vm, ngray, level, capacity, origin, size, allow_empty, where=""):
    """Raise :class:`CarveError` for an octree overflow (from the core's true GRAY counts
    ``ngray (level,)``, naming the level, the count and the capacity) and, unless
    ``allow_empty``, for a model with no occupied voxel."""
    for lv in range(1, level):
        need = int(ngray[lv])
        if need > capacity[lv]:
            room = suggest_capacity(need, lv, level)
            raise OctreeOverflowError(
                f"{where}octree overflow at level {lv} ({size / 2 ** lv:g} mm octants): {need} GRAY octants, "
                f"capacity {capacity[lv]}", suggested=room,
                hint=f"pass a larger capacity= (e.g. capacity={room}) or "
                     "check the masks (a mask that covers the whole image makes everything GRAY)",
                cli_hint=f"give --capacity {room} (python -m jaxhand.carve) "
                         "or a lower --level, or check the masks (a mask that covers the whole image "
                         "makes everything GRAY)")
    if allow_empty or (np.asarray(vm.colours[-1]) >= GRAY).any():  # the usual, cheap answer
        return
    counts = count_colours(vm.colours)
    if counts[:, 0].sum() + counts[-1, 1] == 0:
        raise CarveError(f"{where}the silhouettes have no common volume in the {_ws_text(origin, size)}: every "
                         "octant was carved away; check the calibration, the masks and the workspace")


def check_empty(sat, cameras, allow_empty):
    """Raise :class:`SilhouetteError` for a view whose mask has no hand pixel (by the
    tables' totals; ``sat (N, H + 1, W + 1)`` or ``(B, N, H + 1, W + 1)``), unless
    ``allow_empty``."""
    if allow_empty:
        return
    totals = sat[..., -1, -1]
    if totals.all():
        return
    empty = np.argwhere(totals == 0)
    if len(empty):
        e = empty[0]
        frame = f" of frame {e[0]}" if totals.ndim == 2 else ""
        raise SilhouetteError(f"mask of camera {cameras[e[-1]].name!r}{frame} is empty (no hand pixel): "
                              "nothing to carve", hint="pass allow_empty=True to get an empty VoxelModel",
                              cli_hint="check that camera's mask file (is the hand in view?)")
