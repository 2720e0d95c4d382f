"""The octant test: project an octant's corners, take their widened bounding rectangle per
view, colour the octant by summed-area look-ups.

The 8 corners of an octant are projected (OpenCV model, distortion included) and their
bounding rectangle ``[umin, umax] x [vmin, vmax]`` is widened by ``pad`` pixels on each
side; every pixel whose square (centre at integer coordinates, side 1) meets the widened
rectangle is counted, by 4 look-ups in a summed-area table of the mask. WHITE: no hand
pixel in some view; BLACK: the rectangle lies inside the image and holds only hand pixels
in every view; GRAY otherwise. Why it is conservative:

* without distortion, the image of a convex cube is the convex hull of its projected
  corners, so the rectangle contains the octant's whole image; with distortion the image of
  the hull can bulge out of the corners' rectangle by at most ``M d**2 / 2`` px (``d``: the
  octant's extent in normalised coordinates, ``M``: the largest second derivative of the
  distortion map over the image, estimated per camera), and that bulge is added to the pad
  (:func:`jaxhand.carve.rig.distortion_pads`). The pad of a level also holds the bulges of
  all finer levels, so that a child's rectangle always lies in its parent's: the octree
  then equals the dense carve voxel for voxel;
* the default ``pad = 1`` px absorbs the masks' rasterisation: a hand that covers part of a
  pixel without covering its centre, and sub-pixel calibration error;
* parts of an octant that fall outside the image count as *not hand*: such an octant can be
  WHITE or GRAY but never BLACK. Every view must therefore see the whole hand;
* an octant that reaches behind a camera (a corner at depth <= :data:`NEAR_MM`) gets the
  whole image as its rectangle (never WHITE by that view, never BLACK).

What it holds: the test in JAX for the 8 children of many octants at once
(:func:`classify_children`), a whole level in chunks (:func:`classify_level`), and the
pieces the host-side set-up and the NumPy reference share with it (:func:`to_pixels`,
:func:`pixel_bounds_np`). What it does not hold: the camera set-up and pads
(:mod:`jaxhand.carve.rig`), the tables (:mod:`jaxhand.carve.tables`) or the level loop
(:mod:`jaxhand.carve.core`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..cpu_options import materialise
from ..geometry import distort
from .voxels import BLACK, CHILD_BITS, GRAY, UNUSED, WHITE, unpack_codes

__all__ = ["NEAR_MM", "CHUNK", "to_pixels", "pixel_bounds_np", "classify_children", "classify_level"]

NEAR_MM = 1.0
"""An octant corner closer to a camera plane than this (mm) counts as behind it."""

CHUNK = 256
"""Parents per step of a large level in :func:`classify_level` (256 measured best at
levels 7 and 8)."""


def to_pixels(x, y, K, dist):
    """Normalised image coordinates ``(x, y)`` -> pixels ``(u, v)``: OpenCV distortion
    (:func:`jaxhand.geometry.distort`; skipped when ``dist`` is None) then the intrinsics.
    ``K (..., 3, 3)`` and ``dist (..., 5)`` broadcast against ``x``; NumPy or JAX."""
    if dist is not None:
        x, y = distort(x, y, dist)
    return K[..., 0, 0] * x + K[..., 0, 1] * y + K[..., 0, 2], K[..., 1, 1] * y + K[..., 1, 2]


def pixel_bounds_np(umin, umax, vmin, vmax, pad, H, W):
    """NumPy form of the rectangle rule of :func:`classify_children`: pixel bounds
    ``(x0, x1, y0, y1)`` int64 (exclusive ends) clipped to the ``W x H`` image, of
    rectangles widened by ``pad`` px (broadcastable)."""
    x0 = np.clip(np.floor(umin - pad + 0.5), 0, W).astype(np.int64)
    x1 = np.clip(np.floor(umax + pad + 0.5) + 1, 0, W).astype(np.int64)
    y0 = np.clip(np.floor(vmin - pad + 0.5), 0, H).astype(np.int64)
    y1 = np.clip(np.floor(vmax + pad + 0.5) + 1, 0, H).astype(np.int64)
    return x0, x1, y0, y1


def _rect_bounds(umin, umax, vmin, vmax, front, pad, H, W):
    """Integer pixel bounds of octants from their projected corner bounds, each ``(N, ...)``;
    ``pad`` broadcastable to them (px). Pixel j covers [j - 0.5, j + 0.5), so the widened
    interval [a, b] meets j in ``floor(a + 0.5) .. floor(b + 0.5)``. Returns unclipped
    ``(x0, x1, y0, y1)`` (exclusive ends, kept within [-2, W + 3]); an octant reaching
    behind the camera gets bounds beyond the whole image (never WHITE by that view, never
    BLACK). One output per array so that each is one pass over one window."""
    lo = -2.0
    x0 = jnp.floor(jnp.clip(umin - pad + 0.5, lo, W + 2.0)).astype(jnp.int32)
    x1 = jnp.floor(jnp.clip(umax + pad + 0.5, lo, W + 2.0)).astype(jnp.int32) + 1
    y0 = jnp.floor(jnp.clip(vmin - pad + 0.5, lo, H + 2.0)).astype(jnp.int32)
    y1 = jnp.floor(jnp.clip(vmax + pad + 0.5, lo, H + 2.0)).astype(jnp.int32) + 1
    return (jnp.where(front, x0, -1), jnp.where(front, x1, W + 1),
            jnp.where(front, y0, -1), jnp.where(front, y1, H + 1))


def _rect_colour(bounds, sat_flat, H, W):
    """Colour (``(...)`` int8) of the rectangles of :func:`_rect_bounds`: clipped to the
    image, 4 summed-area look-ups a view; BLACK needs the unclipped rectangle inside the
    image."""
    x0u, x1u, y0u, y1u = bounds
    n = x0u.shape[0]
    e = (slice(None),) + (None,) * (x0u.ndim - 1)
    base = (jnp.arange(n, dtype=jnp.int32) * ((H + 1) * (W + 1)))[e]
    x0, x1 = jnp.clip(x0u, 0, W), jnp.clip(x1u, 0, W)
    r0 = base + jnp.clip(y0u, 0, H) * (W + 1)
    r1 = base + jnp.clip(y1u, 0, H) * (W + 1)
    g = lambda i: sat_flat.at[i].get(mode="promise_in_bounds")
    s = g(r1 + x1) - g(r0 + x1) - g(r1 + x0) + g(r0 + x0)
    area = (x1u - x0u) * (y1u - y0u)
    inside = (x0u >= 0) & (y0u >= 0) & (x1u <= W) & (y1u <= H)
    # Unrolled over views: a reduction over the (major) view axis compiles to a slow loop.
    white = functools.reduce(jnp.logical_or, [s[i] == 0 for i in range(n)])
    black = functools.reduce(jnp.logical_and, [inside[i] & (s[i] == area[i]) for i in range(n)])
    return jnp.where(white, WHITE, jnp.where(black, BLACK, GRAY)).astype(jnp.int8)


def _window(a, op):
    """2x2x2 windows of a ``(N, 3, 3, 3, P)`` corner grid -> ``(N, 8, P)`` child values."""
    a = op(a[:, :-1], a[:, 1:])
    a = op(a[:, :, :-1], a[:, :, 1:])
    a = op(a[:, :, :, :-1], a[:, :, :, 1:])
    return a.reshape(a.shape[0], 8, a.shape[-1])


def classify_children(parent_xyz, h, origin, cams, pad, sat_flat, H, W, pred):
    """Colour ``(8, P)`` int8 of the 8 children of octants ``parent_xyz (P, 3)`` int32.

    ``h``: the children's edge (mm; a scalar or ``(P,)``); ``origin (3,)`` the workspace's
    minimum corner (mm); ``cams``: ``(K (N, 3, 3), dist (N, 5) or None, R (N, 3, 3),
    t (N, 3))`` float32; ``pad`` ``(N, 1)`` or ``(N, P)`` px; ``sat_flat``: the N
    ``(H + 1, W + 1)`` summed-area tables, flattened; ``pred``: a traced true (see
    ``jaxhand.cpu_options.materialise``). The 3x3x3 corners of the children are projected
    once and each child's rectangle is the min/max over its 8. Arrays keep the octant axis minor
    (contiguous), so every step is a vectorised loop over octants."""
    K, dist, R, t = cams
    k3 = jnp.arange(3, dtype=jnp.int32)[:, None]
    # Corner world coordinates along each axis, (3, P): the same expression for every level
    # and carver, so that shared corners round identically and children nest in parents.
    gx, gy, gz = (origin[i] + (2 * parent_xyz[:, i][None] + k3).astype(jnp.float32) * h for i in range(3))
    e = (slice(None), None, None)

    def cam_axis(row):  # camera-frame coordinate ``row`` on the (N, 3, 3, 3, P) grid
        ax = R[:, row, 0][e] * gx[None]  # (N, 3, P) along x
        ay = R[:, row, 1][e] * gy[None]
        az = R[:, row, 2][e] * gz[None]
        return (ax[:, :, None, None] + ay[:, None, :, None]) + (az[:, None, None, :] + t[:, row][:, None, None, None, None])

    # Depth is linear: its minimum over a child box sits at the corner picked by signs.
    bits = jnp.asarray(CHILD_BITS.T)[:, :, None]  # (3, 8, 1)
    r2 = R[:, 2, :]
    zmin = (r2[:, 0, None, None] * (gx[0][None] + bits[0] * h)[None]
            + r2[:, 1, None, None] * (gy[0][None] + bits[1] * h)[None]
            + r2[:, 2, None, None] * (gz[0][None] + bits[2] * h)[None] + t[:, 2, None, None]
            + jnp.sum(jnp.minimum(r2, 0.0), axis=1)[:, None, None] * h)  # (N, 8, P)
    g = (slice(None), None, None, None, None)

    def bounds(zmin, pad):
        xc, yc, z = cam_axis(0), cam_axis(1), cam_axis(2)
        iz = 1.0 / jnp.where(z > NEAR_MM, z, NEAR_MM)  # one division a corner, not two
        u, v = to_pixels(xc * iz, yc * iz, K[g], None if dist is None else dist[g])
        return _rect_bounds(_window(u, jnp.minimum), _window(u, jnp.maximum), _window(v, jnp.minimum),
                            _window(v, jnp.maximum), zmin > NEAR_MM, pad[:, None, :], H, W)

    return _rect_colour(materialise(pred, bounds, zmin, pad), sat_flat, H, W)


def classify_level(parents, n_par, h, origin, cams, pad, sat_flat, H, W, pred, chunk=None):
    """Colours ``(8, cap)`` of the children of the first ``n_par`` of the packed ``parents
    (cap,)``; the rest are UNUSED (other arguments as :func:`classify_children`). A level
    larger than ``chunk`` (default :data:`CHUNK`) is classified in a loop over chunks that
    stops after the last valid parent, so the work follows the real number of GRAY octants
    rather than the capacity (and a step's corner grids stay in the cache)."""
    chunk = CHUNK if chunk is None else chunk
    cap = parents.shape[0]
    valid = (jnp.arange(cap) < n_par)[None, :]
    if cap <= chunk:
        col = classify_children(unpack_codes(parents), h, origin, cams, pad, sat_flat, H, W, pred)
        return jnp.where(valid, col, jnp.int8(UNUSED))
    n = -(-cap // chunk)
    padded = jnp.pad(parents, (0, n * chunk - cap))

    def body(i, out):
        p = jax.lax.dynamic_slice(padded, (i * chunk,), (chunk,))
        col = classify_children(unpack_codes(p), h, origin, cams, pad, sat_flat, H, W, pred)
        return jax.lax.dynamic_update_slice(out, col[None], (i, 0, 0))  # a contiguous block

    out = jnp.full((n, 8, chunk), UNUSED, jnp.int8)
    out = jax.lax.fori_loop(0, (n_par + chunk - 1) // chunk, body, out)
    return jnp.where(valid, out.transpose(1, 0, 2).reshape(8, n * chunk)[:, :cap], jnp.int8(UNUSED))
