"""Dense references for the octree: every finest voxel tested with the same octant test,
in JAX (:func:`carve_dense`) and in NumPy (:func:`carve_numpy`, the benchmark's peer).

What it holds: the two references and the dense jitted core (:func:`dense_core`). Both
return a dense occupancy ``bool (2**L,)*3`` ``[i, j, k]`` along world x, y, z; time grows as
``8**level``. What it does not hold: the octree (:mod:`jaxhand.carve.core`,
:mod:`jaxhand.carve.api`).
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..camera import WORKSPACE_CENTER, WORKSPACE_SIZE_MM, Camera
from .checks import check_inputs, workspace_bounds
from .core import jit_cpu
from .octant import NEAR_MM, classify_children, pixel_bounds_np, to_pixels
from .rig import distortion_pads, stacked_rig
from .tables import summed_area_tables
from .voxels import WHITE

__all__ = ["carve_dense", "carve_numpy", "dense_core"]


def dense_core(sat, K, dist, R, t, origin, pads, *, size, level, H, W, chunk, distorted):
    """The dense occupancy of one frame (arguments as :func:`jaxhand.carve.core.carve_core`;
    ``chunk``: octants of level ``level - 1`` classified per step, bounding memory)."""
    cams = (K, dist if distorted else None, R, t)
    sat_flat = sat.reshape(-1)
    n = 2 ** (level - 1)
    P = n ** 3
    ii = jnp.arange(P, dtype=jnp.int32)
    xyz = jnp.stack([ii // (n * n), (ii // n) % n, ii % n], -1)  # C order over [i, j, k]
    nchunk = -(-P // chunk)
    xyz = jnp.pad(xyz, ((0, nchunk * chunk - P), (0, 0))).reshape(nchunk, chunk, 3)
    col = jax.lax.map(lambda p: classify_children(p, size / 2 ** level, origin, cams, pads[level][:, None],
                                                  sat_flat, H, W, origin[0] == origin[0]).T, xyz)
    col = col.reshape(-1, 8)[:P].reshape(n, n, n, 2, 2, 2)
    return (col != WHITE).transpose(0, 3, 1, 4, 2, 5).reshape(2 * n, 2 * n, 2 * n)


@functools.lru_cache(maxsize=16)
def _dense_fn(size, level, H, W, chunk, distorted):
    # The same compiler options as the octree: the two must round identically.
    return jit_cpu(functools.partial(dense_core, size=size, level=level, H=H, W=W, chunk=chunk,
                                     distorted=distorted))


def carve_dense(masks, cameras: Sequence[Camera], *, level: int = 7, center=WORKSPACE_CENTER,
                size: float = WORKSPACE_SIZE_MM, pad: float = 1.0, chunk: int = 8192) -> jax.Array:
    """The plain dense JAX reference: every voxel of the finest grid is tested with the same
    octant test (no hierarchy). Returns the occupancy ``bool (2**L,)*3`` ``[i, j, k]`` along
    world x, y, z (a JAX array). Time grows as ``8**level`` (memory is chunked)."""
    m, cameras, level, H, W = check_inputs(masks, cameras, level, batched=False)
    origin, size = workspace_bounds(center, size)
    rig = stacked_rig(cameras)
    pads = distortion_pads(rig.np, origin, size, float(pad), level, H, W)
    sat = summed_area_tables(m)
    chunk = int(min(chunk, 8 ** (level - 1)))
    return _dense_fn(size, level, H, W, chunk, rig.distorted)(
        jax.device_put(sat, may_alias=True), *rig.jax, jnp.asarray(origin, jnp.float32), pads)


def _windows(a, op):
    """``op`` over the 2x2x2 corners of each cell of a ``(n + 1,)*3`` grid -> ``(n,)*3``."""
    a = op(a[:-1], a[1:])
    a = op(a[:, :-1], a[:, 1:])
    return op(a[:, :, :-1], a[:, :, 1:])


def carve_numpy(masks, cameras: Sequence[Camera], *, level: int = 7, center=WORKSPACE_CENTER,
                size: float = WORKSPACE_SIZE_MM, pad: float = 1.0) -> np.ndarray:
    """A plain NumPy dense carve (the benchmark's peer; the same test in float64, so a
    voxel whose rectangle edge falls within rounding of a pixel boundary may differ from
    the float32 carvers): project the ``(2**L + 1)**3`` grid corners, take each voxel's
    rectangle, look it up in the summed-area tables. Returns ``bool (2**L,)*3``."""
    m, cameras, level, H, W = check_inputs(masks, cameras, level, batched=False)
    origin, size = workspace_bounds(center, size)
    pads = distortion_pads(stacked_rig(cameras).np, origin, size, float(pad), level, H, W)[level]
    sat = summed_area_tables(m)
    n = 2 ** level
    g = origin[:, None] + size / n * np.arange(n + 1)[None, :]  # (3, n + 1)
    occ = np.ones((n, n, n), bool)
    for v, cam in enumerate(cameras):
        K, d, R, t = (np.asarray(a, np.float64) for a in (cam.K, cam.dist, cam.R, cam.t))
        xc = (R[:, 0, None, None, None] * g[0][:, None, None] + R[:, 1, None, None, None] * g[1][None, :, None]
              + R[:, 2, None, None, None] * g[2][None, None, :] + t[:, None, None, None])
        zs = np.maximum(xc[2], NEAR_MM)
        u, vv = to_pixels(xc[0] / zs, xc[1] / zs, K, d)
        front = _windows(xc[2], np.minimum) > NEAR_MM
        del xc
        x0, x1, y0, y1 = pixel_bounds_np(_windows(u, np.minimum), _windows(u, np.maximum), _windows(vv, np.minimum),
                                         _windows(vv, np.maximum), float(pads[v]), H, W)
        x0, y0 = np.where(front, x0, 0), np.where(front, y0, 0)
        x1, y1 = np.where(front, x1, W), np.where(front, y1, H)
        S = sat[v]
        occ &= (S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]) > 0
    return occ
