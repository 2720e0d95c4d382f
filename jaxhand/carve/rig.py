"""What the carve needs from the cameras and the workspace, computed once on the host and
cached: stacked camera arrays, the distortion pads and the workspace's projected rectangle.

What it holds: :class:`Rig` and :func:`stacked_rig` (the cameras' arrays, stacked per
list of Camera objects), :func:`distortion_pads` (the per-level pads that keep the octant
test conservative under lens distortion), :func:`root_rects` and :func:`root_diag` (the
workspace's rectangle per view and the per-view diagnosis the input checks read), and
:func:`rig_setup` (all of these, cached per rig and workspace). What it does not hold: the
octant test itself (:mod:`jaxhand.carve.octant`) or the error messages
(:mod:`jaxhand.carve.checks`).
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from typing import NamedTuple

import numpy as np

from ..tracing import f32
from .octant import NEAR_MM, pixel_bounds_np, to_pixels
from .voxels import CHILD_BITS

__all__ = ["Rig", "stacked_rig", "distortion_pads", "root_rects", "root_diag", "Setup", "rig_setup"]


class Rig(NamedTuple):
    """The cameras of one carve, stacked along a leading view axis."""

    cams: tuple  # the Camera objects themselves: keeps their ids unique while cached
    jax: tuple  # (K, dist, R, t) stacked float32 JAX arrays, leading view axis
    np: tuple  # the same as float64 NumPy arrays

    @property
    def distorted(self) -> bool:
        """Whether any camera has a non-zero distortion coefficient (a static choice of
        the core: without, the distortion arithmetic is left out)."""
        return bool(np.any(self.np[1]))


_RIGS: "OrderedDict[tuple, Rig]" = OrderedDict()
_LOCK = threading.Lock()


def _cached(cache: OrderedDict, key, make, most: int):
    """``cache[key]``, made by ``make()`` on a miss; least recently used dropped beyond
    ``most`` entries. The lock guards the dict only: two threads may both make a value."""
    with _LOCK:
        hit = cache.get(key)
        if hit is not None:
            cache.move_to_end(key)
            return hit
    value = make()
    with _LOCK:
        cache[key] = value
        while len(cache) > most:
            cache.popitem(last=False)
    return value


def stacked_rig(cams) -> Rig:
    """Stacked camera arrays, cached per list of Camera objects (they are immutable):
    stacking 4 cameras' arrays costs more than a level 7 carve's arithmetic."""
    def make():
        npa = tuple(np.stack([np.asarray(getattr(c, f), np.float64) for c in cams]) for f in ("K", "dist", "R", "t"))
        return Rig(tuple(cams), tuple(f32(a) for a in npa), npa)

    return _cached(_RIGS, tuple(id(c) for c in cams), make, 16)


def _bulge_curvature(K, dist, H, W):
    """``(M, rho)`` of one distorted camera: M, the largest second derivative of its
    normalised -> pixel map, by central differences on a grid 20% larger than the
    undistorted image, times 1.5; rho, the largest normalised radius on that grid."""
    uu, vv = np.meshgrid(np.linspace(-0.2 * W, 1.2 * W, 17), np.linspace(-0.2 * H, 1.2 * H, 13))
    yn = (vv - K[1, 2]) / K[1, 1]
    xn = (uu - K[0, 2] - K[0, 1] * yn) / K[0, 0]
    eps = 1e-3 * max(np.abs(xn).max(), np.abs(yn).max())
    f = lambda dx, dy: np.stack(to_pixels(xn + dx, yn + dy, K, dist))
    fxx = (f(eps, 0) - 2 * f(0, 0) + f(-eps, 0)) / eps ** 2
    fyy = (f(0, eps) - 2 * f(0, 0) + f(0, -eps)) / eps ** 2
    fxy = (f(eps, eps) - f(eps, -eps) - f(-eps, eps) + f(-eps, -eps)) / (4 * eps ** 2)
    M = 1.5 * np.sqrt(fxx ** 2 + fyy ** 2 + 2 * fxy ** 2).max()
    return M, np.sqrt(xn ** 2 + yn ** 2).max()


def distortion_pads(rig_np, origin, size, base_pad, level, H, W) -> np.ndarray:
    """Pads ``(level + 1, N)`` float32 px: ``base_pad`` plus, summed over this and every
    finer level, the distortion bulge bound ``M d**2 / 2`` (0 without distortion); summing
    makes a child's rectangle nest in its parent's, so the octree equals the dense carve.
    ``rig_np``: :attr:`Rig.np`; ``origin (3,)``, ``size``: the workspace (mm)."""
    K, dist, R, t = rig_np
    corners = origin + size * CHILD_BITS.astype(np.float64)
    out = np.zeros((level + 1, K.shape[0]))
    for v in range(K.shape[0]):
        if not np.any(dist[v]):
            continue
        M, rho = _bulge_curvature(K[v], dist[v], H, W)
        zmin = (corners @ R[v, 2] + t[v, 2]).min()
        for lv in range(level + 1):
            h = size / 2 ** lv
            d = math.sqrt(6.0) * (1.0 + rho) * h / max(zmin, h)
            out[lv, v] = 0.5 * M * d * d
    return (base_pad + np.cumsum(out[::-1], axis=0)[::-1]).astype(np.float32)


def root_rects(rig_np, origin, size, pad, H, W):
    """The workspace's projected rectangle per view: ``(x0, x1, y0, y1, front)`` arrays
    ``(N,)`` (pixel bounds clipped to the image; ``front``: the whole cube is in front)."""
    K, dist, R, t = rig_np
    X = origin + size * CHILD_BITS.astype(np.float64)
    xc = np.einsum("vij,cj->vci", R, X) + t[:, None, :]  # (N, 8, 3)
    z = xc[..., 2]
    zs = np.where(z > NEAR_MM, z, NEAR_MM)
    u, vv = to_pixels(xc[..., 0] / zs, xc[..., 1] / zs, K[:, None], dist[:, None])
    return (*pixel_bounds_np(u.min(1), u.max(1), vv.min(1), vv.max(1), pad, H, W), z.min(1) > NEAR_MM)


def root_diag(rects, sat, H, W) -> np.ndarray:
    """Per view ``(N, 4)`` int: hand pixels; hand pixels outside the workspace's projected
    rectangle; pixels of that rectangle inside the image; workspace wholly in front.
    ``rects`` from :func:`root_rects`, ``sat (N, H + 1, W + 1)`` one frame's tables."""
    x0, x1, y0, y1, front = rects
    i = np.arange(len(x0))
    total = sat[:, -1, -1].astype(np.int64)
    inside = sat[i, y1, x1] - sat[i, y0, x1] - sat[i, y1, x0] + sat[i, y0, x0]
    return np.stack([total, np.where(front, total - inside, 0), np.where(front, (x1 - x0) * (y1 - y0), H * W),
                     front.astype(np.int64)], -1)


class Setup(NamedTuple):
    """Everything a carve needs that depends on the cameras and the workspace only."""

    pads: np.ndarray  # (level + 1, N) float32, from distortion_pads
    origin32: np.ndarray  # (3,) float32
    rects: tuple  # the workspace's rectangle per view (see root_rects)


_SETUPS: "OrderedDict[tuple, Setup]" = OrderedDict()


def rig_setup(rig: Rig, origin, size, pad, level, H, W) -> Setup:
    """The :class:`Setup` of a rig and workspace, cached (a few hundred microseconds of
    NumPy a call otherwise)."""
    def make():
        pads = distortion_pads(rig.np, origin, size, pad, level, H, W)
        return Setup(pads, np.asarray(origin, np.float32), root_rects(rig.np, origin, size, pads[0], H, W))

    key = (tuple(id(c) for c in rig.cams), tuple(origin.tolist()), size, pad, level, H, W)
    return _cached(_SETUPS, key, make, 32)
