"""Octree shape from silhouette: N calibrated masks -> a voxel model (the paper's section 3).

The workspace is a cube (``center``, edge ``size`` mm; the paper's 512 mm by default). Level
by level, every GRAY octant is split into 8 children and each child is projected into every
view and classified against the silhouettes:

* WHITE  - its rectangle holds no hand pixel in some view (carved away);
* BLACK  - its rectangle lies inside the image and holds only hand pixels in every view;
* GRAY   - otherwise; split again at the next level.

The voxel model is BLACK (any level) union GRAY (last level). Octant edge at level ``L`` is
``size / 2**L``: 8 mm at L6, 4 mm at L7, 2 mm at L8 for the 512 mm root.

**The octant test** (shared by the octree, :func:`carve_dense` and :func:`carve_numpy`): the
8 corners of the octant are projected (OpenCV model, distortion included) and their bounding
rectangle ``[umin, umax] x [vmin, vmax]`` is widened by ``pad`` pixels on each side; every
pixel whose square (centre at integer coordinates, side 1) meets the widened rectangle is
counted, by 4 look-ups in a summed-area table of the mask. Why it is conservative:

* without distortion, the image of a convex cube is the convex hull of its projected
  corners, so the rectangle contains the octant's whole image; with distortion the image of
  the hull can bulge out of the corners' rectangle by at most ``M d**2 / 2`` px (``d``: the
  octant's extent in normalised coordinates, ``M``: the largest second derivative of the
  distortion map over the image, estimated per camera), and that bulge is added to the pad.
  The pad of a level also holds the bulges of all finer levels, so that a child's rectangle
  always lies in its parent's: the octree then equals the dense carve voxel for voxel;
* the default ``pad = 1`` px absorbs the masks' rasterisation: a hand that covers part of a
  pixel without covering its centre, and sub-pixel calibration error;
* parts of an octant that fall outside the image count as *not hand*: such an octant can be
  WHITE or GRAY but never BLACK. Every view must therefore see the whole hand (a camera that
  sees hand pixels outside the workspace's projection is reported, see :func:`carve`);
* an octant that reaches behind a camera (a corner at depth <= 1 mm) gets the whole image as
  its rectangle (never WHITE by that view, never BLACK).

The octree works on static shapes: a fixed capacity of GRAY octants per level (see
:func:`default_capacity`); a level that needs more raises :class:`CarveError` naming the
level, the capacity and the count (never a silent drop). Octants are kept in Morton order
(children follow their parent), so neighbouring octants hit neighbouring table entries.

Summed-area tables are made on the host by OpenCV (``cv2.integral``, ~0.05 ms a VGA mask)
into an aligned buffer that JAX reads without a copy; everything after that is one jitted
XLA computation per static configuration (views, image size, level, capacities).
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import threading
import time
from collections import OrderedDict
from typing import NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .camera import Camera
from .errors import CarveError, SilhouetteError

__all__ = [
    "WHITE",
    "GRAY",
    "BLACK",
    "UNUSED",
    "VoxelModel",
    "carve",
    "carve_batch",
    "carve_dense",
    "carve_numpy",
    "default_capacity",
    "summed_area_tables",
    "workspace_bounds",
    "trace_count",
]

WHITE, GRAY, BLACK, UNUSED = 0, 1, 2, -1
MAX_LEVEL = 9
_NEAR = 1.0  # mm: an octant corner closer to a camera plane than this counts as behind it
_COORD_BITS = 10  # packed octant code: x | y << 10 | z << 20 (levels <= 10)
_CHILD_BITS = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], np.int32)
_GRID27 = np.array([[a, b, c] for a in range(3) for b in range(3) for c in range(3)], np.int32)

_TRACES = {"carve": 0, "dense": 0}


def trace_count(kind: str = "carve") -> int:
    """How many times the jitted core ``kind`` (``"carve"`` or ``"dense"``) was traced; a
    test uses it to check that carving the same shapes twice compiles once."""
    return _TRACES[kind]


# --------------------------------------------------------------------------- the model


class VoxelModel(eqx.Module):
    """The carved octree and the voxel model it describes.

    Per level ``l = 1..level`` the octree keeps the octants that were tested there (the 8
    children of each GRAY octant of level ``l - 1``), in fixed-capacity arrays:

    * ``parents[l - 1]``: ``(capacity[l - 1],)`` int32 packed codes (``x | y << 10 | z << 20``,
      integer octant coordinates at level ``l - 1``) of the GRAY parents, in Morton order,
      padded with 0;
    * ``colours[l - 1]``: ``(8, capacity[l - 1])`` int8, ``[c, p]`` the colour of child ``c``
      of parent ``p`` (:data:`WHITE`, :data:`GRAY`, :data:`BLACK`; :data:`UNUSED` for padding
      and for parents that are not GRAY). Child ``c`` of parent ``p`` has coordinates
      ``2 p + ((c >> 2) & 1, (c >> 1) & 1, c & 1)``.

    The first levels (up to :data:`HEAD_LEVELS`) are carved in one batch: their parent
    lists hold every octant of the level above (capacity ``8**l``), with the children of
    non-GRAY ones marked UNUSED; the tree is the same as level by level.

    ``counts`` (a property): ``(level + 1, 3)`` the number of BLACK, GRAY, WHITE octants per
    level (row 0 is the root, always GRAY).
    ``origin``: ``(3,)`` the workspace's minimum corner (mm); ``size``: its edge (mm, static).
    Integer voxel ``[i, j, k]`` of the finest level spans ``origin + voxel_size * [i, j, k]``
    to ``+ voxel_size``, along world x, y, z.

    A model from :func:`carve_batch` has a leading frame axis on every array; take one frame
    with :meth:`frame`. Host-side methods (:meth:`occupancy`, :meth:`centers`,
    :meth:`to_trimesh`, :meth:`octants`) work on one frame and return NumPy arrays.
    """

    parents: tuple
    colours: tuple
    origin: jax.Array
    size: float = eqx.field(static=True)
    level: int = eqx.field(static=True)
    capacity: tuple = eqx.field(static=True)

    # -- geometry
    @property
    def voxel_size(self) -> float:
        """Edge of a finest-level voxel in mm (``size / 2**level``)."""
        return self.size / 2 ** self.level

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of the dense finest grid, ``(2**level,) * 3``."""
        n = 2 ** self.level
        return (n, n, n)

    @property
    def batch_shape(self) -> tuple:
        return tuple(self.origin.shape[:-1])

    @property
    def counts(self):
        """``(..., level + 1, 3)`` int32: BLACK, GRAY, WHITE octants per level (row 0: the
        root, GRAY). Counted from the colours (NumPy when concrete, JAX under a trace); a
        level's counts are exact even when the next level overflowed."""
        if not isinstance(self.origin, jax.core.Tracer) and not self.batch_shape:
            return _counts_np(self.colours).astype(np.int32)
        xp = jnp if isinstance(self.origin, jax.core.Tracer) else np
        rows = [xp.broadcast_to(xp.asarray([0, 1, 0], xp.int32), (*self.batch_shape, 3))]
        for col in self.colours:
            c = xp.asarray(col)
            rows.append(xp.stack([xp.sum(c == k, axis=(-2, -1)) for k in (BLACK, GRAY, WHITE)], -1).astype(xp.int32))
        return xp.stack(rows, -2)

    def frame(self, b: int) -> "VoxelModel":
        """Frame ``b`` of a batched model (from :func:`carve_batch`)."""
        if not self.batch_shape:
            raise CarveError("frame(): this VoxelModel has no frame axis")
        return jax.tree.map(lambda x: x[b], self)

    def _single(self, what):
        if self.batch_shape:
            raise CarveError(f"{what}: this VoxelModel holds {self.batch_shape[0]} frames; "
                             "take one with vm.frame(b)")

    # -- counts
    @property
    def n_black(self) -> np.ndarray:
        return np.asarray(self.counts[..., 0])

    @property
    def n_gray(self) -> np.ndarray:
        return np.asarray(self.counts[..., 1])

    @property
    def n_white(self) -> np.ndarray:
        return np.asarray(self.counts[..., 2])

    def count_table(self) -> list[dict]:
        """Per level: ``{"level", "edge_mm", "black", "gray", "white", "capacity"}``."""
        self._single("count_table()")
        c = np.asarray(self.counts)
        edge = self.size
        rows = []
        for lv in range(self.level + 1):
            rows.append({"level": lv, "edge_mm": edge / 2 ** lv, "black": int(c[lv, 0]),
                         "gray": int(c[lv, 1]), "white": int(c[lv, 2]),
                         "capacity": self.capacity[lv] if lv < self.level else None})
        return rows

    @property
    def n_occupied(self) -> int:
        """Number of occupied finest voxels (BLACK of every level, expanded, plus GRAY of the
        last level)."""
        self._single("n_occupied")
        c = np.asarray(self.counts, dtype=np.int64)
        return int(sum(c[lv, 0] * 8 ** (self.level - lv) for lv in range(self.level + 1)) + c[-1, 1])

    # -- the octree, level by level
    def octants(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """The octants tested at ``level`` (1..``self.level``): ``(coords (M, 3) int, colour
        (M,) int8)``, integer coordinates at that level, padding removed."""
        self._single("octants()")
        if not 1 <= level <= self.level:
            raise CarveError(f"octants(level={level}): level must be in 1..{self.level}")
        par = _unpack_np(np.asarray(self.parents[level - 1]))
        col = np.asarray(self.colours[level - 1])  # (8, P)
        coords = (2 * par[None, :, :] + _CHILD_BITS[:, None, :]).reshape(-1, 3)
        col = col.reshape(-1)
        keep = col != UNUSED
        return coords[keep], col[keep]

    def occupancy(self) -> np.ndarray:
        """Dense finest-level occupancy (BLACK u GRAY), ``bool (2**L, 2**L, 2**L)`` indexed
        ``[i, j, k]`` along world x, y, z from the workspace's minimum corner."""
        self._single("occupancy()")
        occ = np.zeros((1, 1, 1), bool)
        for lv in range(1, self.level + 1):
            occ = occ.repeat(2, 0).repeat(2, 1).repeat(2, 2)
            coords, col = self.octants(lv)
            sel = (col == BLACK) | ((col == GRAY) if lv == self.level else False)
            c = coords[sel]
            occ[c[:, 0], c[:, 1], c[:, 2]] = True
        return occ

    def indices(self) -> np.ndarray:
        """``(M, 3)`` integer ``[i, j, k]`` of the occupied finest voxels (C order)."""
        return np.argwhere(self.occupancy())

    def centers(self) -> np.ndarray:
        """``(M, 3)`` float32 centres (mm, world) of the occupied finest voxels."""
        ijk = self.indices()
        return (np.asarray(self.origin, np.float64) + (ijk + 0.5) * self.voxel_size).astype(np.float32)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (mm) of the occupied voxels, ``(lo (3,), hi (3,))``; raises
        :class:`CarveError` for an empty model."""
        ijk = self.indices()
        if len(ijk) == 0:
            raise CarveError("bounds(): the voxel model is empty")
        o = np.asarray(self.origin, np.float64)
        return o + ijk.min(0) * self.voxel_size, o + (ijk.max(0) + 1) * self.voxel_size

    def to_trimesh(self, method: str = "boxes"):
        """A ``trimesh.Trimesh`` of the model in world mm: ``"boxes"`` (the exposed faces of
        the occupied voxels, watertight) or ``"marching_cubes"`` (needs scikit-image)."""
        import trimesh

        self._single("to_trimesh()")
        occ = self.occupancy()
        h = self.voxel_size
        o = np.asarray(self.origin, np.float64)
        if not occ.any():
            return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
        if method == "marching_cubes":
            try:
                from skimage.measure import marching_cubes
            except ImportError:
                raise CarveError("to_trimesh(method='marching_cubes') needs scikit-image; "
                                 "use method='boxes'") from None
            verts, faces, _, _ = marching_cubes(np.pad(occ, 1).astype(np.float32), 0.5)
            return trimesh.Trimesh(o + (verts - 0.5) * h, faces[:, ::-1])
        if method != "boxes":
            raise CarveError(f"to_trimesh: unknown method {method!r}; use 'boxes' or 'marching_cubes'")
        return _box_mesh(occ, o, h)


def _box_mesh(occ, origin, h):
    import trimesh

    p = np.pad(occ, 1)
    quads = []
    # For each axis and side: faces between an occupied cell and an empty neighbour.
    for ax in range(3):
        for side in (0, 1):
            nb = np.roll(p, -1 if side else 1, axis=ax)
            cells = np.argwhere(p & ~nb) - 1  # back to unpadded indices
            if not len(cells):
                continue
            u, w = [a for a in range(3) if a != ax]
            base = cells.astype(np.float64)
            base[:, ax] += side
            c = np.repeat(base[:, None, :], 4, axis=1)
            c[:, 1, u] += 1
            c[:, 2, u] += 1
            c[:, 2, w] += 1
            c[:, 3, w] += 1
            # Orient outward: the (u, w) winding is right-handed about +ax when side == 1.
            sign = (1 if side else -1) * (1 if (w - u) % 3 == 1 else -1)
            if sign < 0:
                c = c[:, ::-1]
            quads.append(c)
    q = np.concatenate(quads)
    verts = origin + q.reshape(-1, 3) * h
    idx = np.arange(len(q) * 4).reshape(-1, 4)
    faces = np.concatenate([idx[:, [0, 1, 2]], idx[:, [0, 2, 3]]])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh.merge_vertices()
    return mesh


def _unpack_np(code):
    m = (1 << _COORD_BITS) - 1
    return np.stack([code & m, (code >> _COORD_BITS) & m, (code >> 2 * _COORD_BITS) & m], -1).astype(np.int64)


def _unpack(code):
    m = (1 << _COORD_BITS) - 1
    return jnp.stack([code & m, (code >> _COORD_BITS) & m, (code >> 2 * _COORD_BITS) & m], -1)


def _pack(xyz):
    return xyz[..., 0] | (xyz[..., 1] << _COORD_BITS) | (xyz[..., 2] << 2 * _COORD_BITS)


# --------------------------------------------------------------------------- capacity


def default_capacity(level: int, *, size: float = 512.0, area_mm2: float = 2.0e5) -> tuple[int, ...]:
    """Default GRAY capacity per level ``0..level-1`` (level ``level`` keeps no GRAY list).

    A GRAY octant straddles the visual hull's surface, so their number grows like the hull's
    area over an octant's face: ``capacity[l] = min(8**l, max(512, ceil(area_mm2 / edge_l**2)))``
    rounded up to a multiple of 64 (the floor leaves coarse levels room for the wide pads
    of strongly distorted cameras). The default ``area_mm2`` is about twice what the
    simulated hand needs in its worst tested poses (6469 GRAY at level 7 of the 512 mm
    cube, capacity 12544; 1315 at level 6, capacity 3136). The last level's work is
    ``8 * capacity[level - 1]`` octants, so this is also what the carve costs.
    """
    if not 1 <= int(level) <= MAX_LEVEL:
        raise CarveError(f"level must be in 1..{MAX_LEVEL}, got {level}")
    caps = [1]
    for lv in range(1, int(level)):
        edge = size / 2 ** lv
        c = max(int(math.ceil(area_mm2 / edge ** 2)), 512)  # coarse levels: room for distortion pads
        caps.append(min(8 ** lv, -(-c // 64) * 64))
    return tuple(caps)


def _resolve_capacity(capacity, level, size):
    if capacity is None:
        return default_capacity(level, size=size)
    if isinstance(capacity, (int, np.integer)):
        # A single number is the capacity of the last GRAY level; coarser levels scale by
        # 1/4 a level (with the default's floor of 512).
        caps = [1]
        for lv in range(1, level):
            c = int(math.ceil(int(capacity) / 4 ** (level - 1 - lv)))
            caps.append(min(8 ** lv, c if lv == level - 1 else max(c, 512)))
        return tuple(caps)
    caps = tuple(int(c) for c in capacity)
    if len(caps) != level:
        raise CarveError(f"capacity: expected {level} numbers (GRAY capacity of levels 0..{level - 1}), "
                         f"got {len(caps)}")
    if caps[0] != 1 or any(c < 1 for c in caps):
        raise CarveError(f"capacity: level 0 holds the root (capacity 1) and every level needs >= 1, got {caps}")
    return caps


# --------------------------------------------------------------------------- summed-area tables


_BUFFERS = threading.local()


def _aligned_empty(shape, dtype, align=64):
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.empty(n + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off:off + n].view(dtype).reshape(shape)


def _binary_u8(masks: np.ndarray, out=None) -> np.ndarray:
    if masks.dtype == np.bool_:
        return masks.view(np.uint8)
    if masks.dtype == np.uint8:
        import cv2

        # {0, 255} captures and arbitrary non-zero labels -> {0, 1} (SIMD, ~15 us a view)
        flat = masks.reshape(-1, masks.shape[-1])
        dst = None if out is None else out.reshape(flat.shape)
        return cv2.threshold(flat, 0, 1, cv2.THRESH_BINARY, dst=dst)[1].reshape(masks.shape)
    return (masks != 0).view(np.uint8)


def summed_area_tables(masks, *, out=None, scratch=None) -> np.ndarray:
    """Summed-area tables of binary masks: ``(..., H, W)`` (non-zero = hand) ->
    ``(..., H + 1, W + 1)`` int32 with ``S[y, x] = #hand pixels in rows < y, columns < x``.
    Made by ``cv2.integral`` into a 64-byte aligned buffer (``out`` to reuse one; ``scratch``
    a uint8 buffer of the masks' shape for the binarised masks)."""
    import cv2

    m = _binary_u8(np.ascontiguousarray(masks), scratch)
    lead, (H, W) = m.shape[:-2], m.shape[-2:]
    flat = m.reshape(-1, H, W)
    if out is None:
        out = _aligned_empty((*lead, H + 1, W + 1), np.int32)
    o = out.reshape(-1, H + 1, W + 1)
    for i in range(flat.shape[0]):
        cv2.integral(flat[i], sum=o[i], sdepth=cv2.CV_32S)
    return out


def _reused_sat(masks):
    # One reusable aligned buffer per thread and shape: a fresh 5 MB buffer costs ~0.3 ms of
    # page faults. Safe because carve() waits for its result before it returns.
    key = masks.shape
    bufs = getattr(_BUFFERS, "d", None)
    if bufs is None:
        bufs = _BUFFERS.d = {}
    hit = bufs.get(key)
    if hit is None:
        if len(bufs) > 8:
            bufs.clear()
        hit = bufs[key] = (_aligned_empty((*key[:-2], key[-2] + 1, key[-1] + 1), np.int32),
                           np.empty(key, np.uint8))
    return summed_area_tables(masks, out=hit[0], scratch=hit[1])


# --------------------------------------------------------------------------- the octant test


class _Rig(NamedTuple):
    cams: tuple  # the Camera objects themselves: keeps their ids unique while cached
    jax: tuple  # (K, dist, R, t) stacked float32 JAX arrays, leading view axis
    np: tuple  # the same as float64 NumPy arrays

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.np[1]))


_RIGS: "OrderedDict[tuple, _Rig]" = OrderedDict()
_RIGS_LOCK = threading.Lock()


def _rig(cams) -> _Rig:
    """Stacked camera arrays, cached per list of Camera objects (they are immutable):
    stacking 4 cameras' arrays costs more than a level 7 carve's arithmetic."""
    key = tuple(id(c) for c in cams)
    with _RIGS_LOCK:
        hit = _RIGS.get(key)
        if hit is not None:
            _RIGS.move_to_end(key)
            return hit
    npa = tuple(np.stack([np.asarray(getattr(c, f), np.float64) for c in cams]) for f in ("K", "dist", "R", "t"))
    rig_ = _Rig(tuple(cams), tuple(jnp.asarray(a, jnp.float32) for a in npa), npa)
    with _RIGS_LOCK:
        _RIGS[key] = rig_
        while len(_RIGS) > 16:
            _RIGS.popitem(last=False)
    return rig_


def _distort_to_pixels(xc, yc, z, K, dist, e):
    iz = 1.0 / jnp.where(z > _NEAR, z, _NEAR)  # one division a corner, not two
    x, y = xc * iz, yc * iz
    if dist is None:  # no camera of the rig is distorted (a static choice)
        return K[:, 0, 0][e] * x + K[:, 0, 1][e] * y + K[:, 0, 2][e], K[:, 1, 1][e] * y + K[:, 1, 2][e]
    k1, k2, p1, p2, k3 = (dist[:, i][e] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    u = K[:, 0, 0][e] * xd + K[:, 0, 1][e] * yd + K[:, 0, 2][e]
    v = K[:, 1, 1][e] * yd + K[:, 1, 2][e]
    return u, v


def _materialise(pred, f, *args):
    """``f(*args)`` computed into buffers of its own. XLA CPU fuses cheap-looking producers
    into every gather that reads them, re-evaluating (scalar, per gathered element) the
    whole projection for each of the four look-ups; the branch of a conditional is a fusion
    boundary. ``pred`` is always true at run time but unknown to the compiler."""
    zeros = lambda *a: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(f, *a))
    return jax.lax.cond(pred, f, zeros, *args)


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
    """Colour (``(...)`` int8) and per-view hand-pixel sums (``(N, ...)``) of the
    rectangles of :func:`_rect_bounds`: clipped to the image, 4 summed-area look-ups a
    view; BLACK needs the unclipped rectangle inside the image."""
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
    colour = jnp.where(white, WHITE, jnp.where(black, BLACK, GRAY)).astype(jnp.int8)
    return colour, s


def _window(a, op):
    """2x2x2 windows of a ``(N, 3, 3, 3, P)`` corner grid -> ``(N, 8, P)`` child values."""
    a = op(a[:, :-1], a[:, 1:])
    a = op(a[:, :, :-1], a[:, :, 1:])
    a = op(a[:, :, :, :-1], a[:, :, :, 1:])
    return a.reshape(a.shape[0], 8, a.shape[-1])


def _classify_children(parent_xyz, h, origin, cams, pad, sat_flat, H, W, pred):
    """Colour ``(8, P)`` int8 of the 8 children of octants ``parent_xyz (P, 3)`` int32;
    ``h``: the children's edge (mm; a scalar or ``(P,)``), ``pad`` ``(N, 1)`` or ``(N, P)``
    px. The 3x3x3 corners of the children are projected once and each child's rectangle is
    the min/max over its 8. Arrays keep the octant axis minor (contiguous), so every step
    is a vectorised loop over octants."""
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
    bits = jnp.asarray(_CHILD_BITS.T)[:, :, None]  # (3, 8, 1)
    r2 = R[:, 2, :]
    zmin = (r2[:, 0, None, None] * (gx[0][None] + bits[0] * h)[None]
            + r2[:, 1, None, None] * (gy[0][None] + bits[1] * h)[None]
            + r2[:, 2, None, None] * (gz[0][None] + bits[2] * h)[None] + t[:, 2, None, None]
            + jnp.sum(jnp.minimum(r2, 0.0), axis=1)[:, None, None] * h)  # (N, 8, P)

    def bounds(zmin, pad):
        xc, yc, z = cam_axis(0), cam_axis(1), cam_axis(2)
        u, v = _distort_to_pixels(xc, yc, z, K, dist, (slice(None), None, None, None, None))
        return _rect_bounds(_window(u, jnp.minimum), _window(u, jnp.maximum), _window(v, jnp.minimum),
                            _window(v, jnp.maximum), zmin > _NEAR, pad[:, None, :], H, W)

    return _rect_colour(_materialise(pred, bounds, zmin, pad), sat_flat, H, W)[0]


CHUNK = 256  # parents per step of a large level (256 measured best at levels 7 and 8)


def _classify_level(parents, n_par, h, origin, cams, pad, sat_flat, H, W, pred, chunk=None):
    """Colours ``(8, cap)`` of the children of the first ``n_par`` of the packed ``parents
    (cap,)``; the rest are UNUSED. A level larger than ``chunk`` is classified in a loop
    over chunks that stops after the last valid parent, so the work follows the real
    number of GRAY octants rather than the capacity (and a step's corner grids stay in
    the cache)."""
    chunk = CHUNK if chunk is None else chunk
    cap = parents.shape[0]
    valid = (jnp.arange(cap) < n_par)[None, :]
    if cap <= chunk:
        col = _classify_children(_unpack(parents), h, origin, cams, pad, sat_flat, H, W, pred)
        return jnp.where(valid, col, jnp.int8(UNUSED))
    n = -(-cap // chunk)
    padded = jnp.pad(parents, (0, n * chunk - cap))

    def body(i, out):
        p = jax.lax.dynamic_slice(padded, (i * chunk,), (chunk,))
        col = _classify_children(_unpack(p), h, origin, cams, pad, sat_flat, H, W, pred)
        return jax.lax.dynamic_update_slice(out, col[None], (i, 0, 0))  # a contiguous block

    out = jnp.full((n, 8, chunk), UNUSED, jnp.int8)
    out = jax.lax.fori_loop(0, (n_par + chunk - 1) // chunk, body, out)
    return jnp.where(valid, out.transpose(1, 0, 2).reshape(8, n * chunk)[:, :cap], jnp.int8(UNUSED))


def _pix_np(x, y, K, d):
    """OpenCV distortion + intrinsics in NumPy; ``K (..., 3, 3)`` and ``d (5, ...)``
    broadcast against ``x``, ``y``."""
    r2 = x * x + y * y
    radial = 1 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
    xd = x * radial + 2 * d[2] * x * y + d[3] * (r2 + 2 * x * x)
    yd = y * radial + d[2] * (r2 + 2 * y * y) + 2 * d[3] * x * y
    return K[..., 0, 0] * xd + K[..., 0, 1] * yd + K[..., 0, 2], K[..., 1, 1] * yd + K[..., 1, 2]


def _pads(rig_np, origin, size, base_pad, level, H, W) -> np.ndarray:
    """Pads ``(level + 1, N)`` px: ``base_pad`` plus, summed over this and every finer
    level, the distortion bulge bound ``M d**2 / 2`` (0 without distortion); summing makes
    a child's rectangle nest in its parent's, so the octree equals the dense carve."""
    K, dist, R, t = rig_np
    n = K.shape[0]
    corners = origin + size * _CHILD_BITS.astype(np.float64)
    out = np.zeros((level + 1, n))
    for v in range(n):
        if not np.any(dist[v]):
            continue
        # M: largest second derivative of the normalised -> pixel map, by central
        # differences on a grid 20% larger than the undistorted image, times 1.5.
        uu, vv = np.meshgrid(np.linspace(-0.2 * W, 1.2 * W, 17), np.linspace(-0.2 * H, 1.2 * H, 13))
        yn = (vv - K[v, 1, 2]) / K[v, 1, 1]
        xn = (uu - K[v, 0, 2] - K[v, 0, 1] * yn) / K[v, 0, 0]
        eps = 1e-3 * max(np.abs(xn).max(), np.abs(yn).max())
        f = lambda dx, dy: np.stack(_pix_np(xn + dx, yn + dy, K[v], dist[v]))
        fxx = (f(eps, 0) - 2 * f(0, 0) + f(-eps, 0)) / eps ** 2
        fyy = (f(0, eps) - 2 * f(0, 0) + f(0, -eps)) / eps ** 2
        fxy = (f(eps, eps) - f(eps, -eps) - f(-eps, eps) + f(-eps, -eps)) / (4 * eps ** 2)
        M = 1.5 * np.sqrt(fxx ** 2 + fyy ** 2 + 2 * fxy ** 2).max()
        rho = np.sqrt(xn ** 2 + yn ** 2).max()
        zmin = (corners @ R[v, 2] + t[v, 2]).min()
        for lv in range(level + 1):
            h = size / 2 ** lv
            d = math.sqrt(6.0) * (1.0 + rho) * h / max(zmin, h)
            out[lv, v] = 0.5 * M * d * d
    return (base_pad + np.cumsum(out[::-1], axis=0)[::-1]).astype(np.float32)


def _root_rects(rig_np, origin, size, pad, H, W):
    """The workspace's projected rectangle per view: ``(x0, x1, y0, y1, front)`` arrays (N,)."""
    K, dist, R, t = rig_np
    X = origin + size * _CHILD_BITS.astype(np.float64)
    xc = np.einsum("vij,cj->vci", R, X) + t[:, None, :]  # (N, 8, 3)
    z = xc[..., 2]
    front = z.min(1) > _NEAR
    zs = np.where(z > _NEAR, z, _NEAR)
    u, vv = _pix_np(xc[..., 0] / zs, xc[..., 1] / zs, K[:, None], dist.T[:, :, None])
    x0 = np.clip(np.floor(u.min(1) - pad + 0.5), 0, W).astype(np.int64)
    x1 = np.clip(np.floor(u.max(1) + pad + 0.5) + 1, 0, W).astype(np.int64)
    y0 = np.clip(np.floor(vv.min(1) - pad + 0.5), 0, H).astype(np.int64)
    y1 = np.clip(np.floor(vv.max(1) + pad + 0.5) + 1, 0, H).astype(np.int64)
    return x0, x1, y0, y1, front


def _root_diag(rects, sat, H, W) -> np.ndarray:
    """Per view ``(N, 4)`` int: hand pixels; hand pixels outside the workspace's projected
    rectangle; pixels of that rectangle inside the image; workspace wholly in front."""
    x0, x1, y0, y1, front = rects
    i = np.arange(len(x0))
    total = sat[:, -1, -1].astype(np.int64)
    inside = sat[i, y1, x1] - sat[i, y0, x1] - sat[i, y1, x0] + sat[i, y0, x0]
    return np.stack([total, np.where(front, total - inside, 0), np.where(front, (x1 - x0) * (y1 - y0), H * W),
                     front.astype(np.int64)], -1)


class _Setup(NamedTuple):
    pads: np.ndarray  # (level + 1, N) float32
    origin32: np.ndarray  # (3,) float32
    rects: tuple  # the workspace's rectangle per view (see _root_rects)


_SETUPS: "OrderedDict[tuple, _Setup]" = OrderedDict()


def _setup(rig_, origin, size, pad, level, H, W):
    """Everything that depends on the cameras and the workspace only, cached (a few
    hundred microseconds of NumPy a call otherwise)."""
    key = (tuple(id(c) for c in rig_.cams), tuple(origin.tolist()), size, pad, level, H, W)
    with _RIGS_LOCK:
        hit = _SETUPS.get(key)
    if hit is not None:
        return hit
    pads = _pads(rig_.np, origin, size, pad, level, H, W)
    st = _Setup(pads, np.asarray(origin, np.float32), _root_rects(rig_.np, origin, size, pads[0], H, W))
    with _RIGS_LOCK:
        _SETUPS[key] = st
        while len(_SETUPS) > 32:
            _SETUPS.popitem(last=False)
    return st


def _counts_np(colours) -> np.ndarray:
    """``(level + 1, 3)`` BLACK, GRAY, WHITE per level from one frame's colour arrays."""
    rows = [np.array([0, 1, 0], np.int64)]
    for col in colours:
        b = np.bincount(np.asarray(col).reshape(-1).view(np.uint8), minlength=256)  # UNUSED -> 255
        rows.append(np.array([b[BLACK], b[GRAY], b[WHITE]], np.int64))
    return np.stack(rows)


# --------------------------------------------------------------------------- the jitted core


@functools.lru_cache(maxsize=None)
def _head_layout(s):
    """All octants of levels ``0..s-1`` in Morton order (each level's list is its parents'
    children in order): ``(coords (P, 3) int32, level (P,) int32, offsets)``."""
    coords = [np.zeros((1, 3), np.int32)]
    for _ in range(1, s):
        coords.append((2 * coords[-1][:, None, :] + _CHILD_BITS[None]).reshape(-1, 3))
    lv = np.concatenate([np.full(len(c), i, np.int32) for i, c in enumerate(coords)])
    offs = np.cumsum([0] + [len(c) for c in coords])
    return np.concatenate(coords), lv, tuple(int(o) for o in offs)


def _compact(gray, xyz, cap):
    """Stable compaction of the GRAY children ``gray (8, P)`` of parents ``xyz (P, 3)`` into
    ``cap`` packed codes (Morton order kept). Returns ``(codes (cap,), count)``; count is
    the true number even when it exceeds ``cap`` (the rest are dropped and reported)."""
    g = gray.astype(jnp.int32)
    # Exclusive prefix over the 8 children, unrolled (an integer matmul is a slow loop here).
    acc, rows = jnp.zeros_like(g[0]), []
    for c in range(8):
        rows.append(acc)
        acc = acc + g[c]
    per = acc
    rank = jnp.stack(rows)
    start = jnp.cumsum(per) - per
    pos = jnp.where(gray, start[None, :] + rank, cap)
    child = _pack(2 * xyz[None, :, :] + jnp.asarray(_CHILD_BITS)[:, None, :])
    codes = jnp.zeros((cap,), jnp.int32).at[pos.reshape(-1)].set(child.reshape(-1), mode="drop")
    return codes, jnp.sum(per)


def _carve_core(sat, K, dist, R, t, origin, pads, *, size, level, capacity, H, W, head, distorted):
    _TRACES["carve"] += 1
    cams = (K, dist if distorted else None, R, t)
    sat_flat = sat.reshape(-1)
    pred = origin[0] == origin[0]  # true at run time (origin is finite), unknown to XLA
    out_par, out_col = [], []
    ngray = [jnp.int32(0)] * level  # true GRAY counts of the compacted levels (overflow check)

    # The head: every octant of levels 0..s-1 is split in one batch (tiny levels cost
    # their fixed per-operation overhead, not arithmetic). Because a child's rectangle
    # lies in its parent's, an octant below a WHITE (BLACK) one is WHITE (BLACK) too, so
    # keeping the children of GRAY octants only gives exactly the level-by-level octree.
    s = min(head, level)
    hxyz, hlv, offs = _head_layout(s)
    # Padded to a power of two: XLA CPU recovers multi-indices by division, cheap then.
    npad = 1 << int(math.ceil(math.log2(len(hxyz))))
    pxyz = np.concatenate([hxyz, np.zeros((npad - len(hxyz), 3), np.int32)])
    plv = np.concatenate([hlv, np.zeros(npad - len(hlv), np.int32)])
    h = jnp.asarray(size / 2.0 ** (plv + 1), jnp.float32)
    col = _classify_children(jnp.asarray(pxyz), h, origin, cams, pads[jnp.asarray(plv) + 1].T, sat_flat, H, W, pred)
    parent_gray = jnp.ones((1,), bool)
    for lv in range(1, s + 1):
        c = jnp.where(parent_gray[None, :], col[:, offs[lv - 1]:offs[lv]], jnp.int8(UNUSED))  # (8, 8**(lv-1))
        out_par.append(jnp.asarray(_pack(hxyz[offs[lv - 1]:offs[lv]])))
        out_col.append(c)
        parent_gray = (c == GRAY).T.reshape(-1)  # level-lv octants in Morton order
    if s < level:
        xyz = jnp.asarray(hxyz[offs[s - 1]:offs[s]])
        parents, n_par = _compact(out_col[-1] == GRAY, xyz, capacity[s])
        ngray[s] = n_par
        n_par = jnp.minimum(n_par, capacity[s])

    for lv in range(s + 1, level + 1):
        colour = _classify_level(parents, n_par, size / 2 ** lv, origin, cams, pads[lv][:, None],
                                 sat_flat, H, W, pred)
        out_par.append(parents)
        out_col.append(colour)
        if lv < level:
            parents, n_par = _compact(colour == GRAY, _unpack(parents), capacity[lv])
            ngray[lv] = n_par
            n_par = jnp.minimum(n_par, capacity[lv])
    vm = VoxelModel(tuple(out_par), tuple(out_col), origin, size=size, level=level, capacity=tuple(capacity))
    return vm, jnp.stack(ngray).astype(jnp.int32)


HEAD_LEVELS = 3

# XLA CPU options for these cores (measured on the 2-core target: level 8 carve 5.4 -> 3.5 ms):
# the classic loop emitters vectorise the corner-grid windows better than the new fusion
# emitters here; min/max need no NaN propagation (every value is finite); 512-bit vectors.
_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_cpu_enable_fast_min_max": True,
                "xla_cpu_prefer_vector_width": 512}


@functools.lru_cache(maxsize=1)
def _compiler_options() -> dict | None:
    """The CPU options when this jaxlib accepts them (checked once on a tiny function)."""
    if jax.default_backend() != "cpu":
        return None
    try:
        jax.jit(lambda x: jnp.minimum(x, 1.0), compiler_options=_CPU_OPTIONS)(jnp.zeros(8)).block_until_ready()
        return dict(_CPU_OPTIONS)
    except Exception:  # an unknown option on another jaxlib: plain compilation
        return None


def _jit(f):
    opts = _compiler_options()
    return jax.jit(f, compiler_options=opts) if opts else jax.jit(f)


@functools.lru_cache(maxsize=64)
def _core_fn(size, level, capacity, H, W, batched, distorted):
    f = functools.partial(_carve_core, size=size, level=level, capacity=capacity, H=H, W=W, head=HEAD_LEVELS,
                          distorted=distorted)
    if batched:
        f = jax.vmap(f, in_axes=(0, None, None, None, None, None, None))
    return _jit(f)


# --------------------------------------------------------------------------- the public API


def workspace_bounds(center=(0.0, 0.0, 0.0), size=512.0) -> tuple[np.ndarray, float]:
    """``(origin (3,), size)``: the minimum corner and edge (mm) of a workspace cube, checked."""
    c = np.asarray(center, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise CarveError(f"workspace center must be 3 finite numbers (mm), got {center!r}")
    s = float(size)
    if not math.isfinite(s) or s <= 0:
        raise CarveError(f"workspace size must be a finite edge > 0 mm, got {size!r}")
    return c - s / 2, s


def _check_inputs(masks, cameras, level, batched):
    if isinstance(cameras, Camera):
        raise CarveError("cameras: pass a list of Camera (one per view), not one Camera")
    cameras = list(cameras)
    if not cameras or not all(isinstance(c, Camera) for c in cameras):
        raise CarveError("cameras: expected a non-empty list of jaxhand Camera")
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 1 <= level <= MAX_LEVEL:
        raise CarveError(f"level must be an integer in 1..{MAX_LEVEL}, got {level!r}")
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


def _check_views(diag, cameras, origin, size, where=""):
    for v, cam in enumerate(cameras):
        total, outside, seen, front = (int(x) for x in diag[v])
        if not front:
            raise CarveError(f"{where}camera {cam.name!r}: part of the {_ws_text(origin, size)} is behind or "
                             "at the camera; shrink or move the workspace")
        if seen == 0:
            raise CarveError(f"{where}camera {cam.name!r} does not see the {_ws_text(origin, size)}")
        if outside > 0:
            raise CarveError(f"{where}camera {cam.name!r}: {outside} of {total} hand pixels lie outside the "
                             f"projection of the {_ws_text(origin, size)}: the workspace does not contain the hand")


def _check_result(vm, ngray, level, capacity, origin, size, allow_empty, where=""):
    """Overflow (from the core's true GRAY counts) and, unless allowed, an empty model."""
    for lv in range(1, level):
        need = int(ngray[lv])
        if need > capacity[lv]:
            raise CarveError(f"{where}octree overflow at level {lv} ({size / 2 ** lv:g} mm octants): {need} GRAY "
                             f"octants, capacity {capacity[lv]}; pass a larger capacity= (e.g. "
                             f"capacity={_suggest(need, lv, level)}) or check the masks (a mask that covers "
                             "the whole image makes everything GRAY)")
    if allow_empty or (np.asarray(vm.colours[-1]) >= GRAY).any():  # the usual, cheap answer
        return
    counts = _counts_np(vm.colours)
    if counts[:, 0].sum() + counts[-1, 1] == 0:
        raise CarveError(f"{where}the silhouettes have no common volume in the {_ws_text(origin, size)}: every "
                         "octant was carved away; check the calibration, the masks and the workspace")


def _suggest(need, lv, level):
    return int(2 * need * 4 ** (level - 1 - lv))


def _check_empty(sat, cameras, allow_empty):
    if allow_empty:
        return
    totals = sat[..., -1, -1]
    if totals.all():
        return
    empty = np.argwhere(totals == 0)
    if len(empty):
        e = empty[0]
        frame = f" of frame {e[0]}" if totals.ndim == 2 else ""
        raise SilhouetteError(f"mask of camera {cameras[e[-1]].name!r}{frame} is empty (no non-zero pixel): "
                              "nothing to carve; pass allow_empty=True to get an empty VoxelModel")


def _effective_capacity(caps, level):
    # Levels of the head hold every octant: their capacity is 8**l by construction.
    s = min(HEAD_LEVELS, level)
    return tuple(8 ** lv if lv < s else c for lv, c in enumerate(caps))


def carve(masks, cameras: Sequence[Camera], *, level: int = 7, center=(0.0, 0.0, 0.0),
          size: float = 512.0, capacity=None, pad: float = 1.0, allow_empty: bool = False) -> VoxelModel:
    """Carve a voxel model from one frame's silhouettes.

    ``masks``: ``(N, H, W)`` any numeric/bool dtype, non-zero = hand (NumPy or JAX);
    ``cameras``: the N :class:`Camera` (all ``W x H``); ``level``: finest level 1..9;
    ``center``/``size``: the workspace cube (mm); ``capacity``: GRAY octants per level
    (None: :func:`default_capacity`; an int: the capacity of level ``level - 1``, coarser
    levels scaled by 1/4 a level; or ``level`` ints); ``pad``: widening of each octant's
    rectangle in px (see the module docstring).

    Raises :class:`SilhouetteError` for malformed masks (shape, size, NaN) and for a view
    whose mask is empty (unless ``allow_empty``, which returns an empty model), and
    :class:`CarveError` for an octree overflow (naming the level and capacity), a camera
    that does not see the workspace or has part of it behind, hand pixels outside the
    workspace's projection, and silhouettes with no common volume.
    """
    m, cameras, level, H, W = _check_inputs(masks, cameras, level, batched=False)
    origin, size = workspace_bounds(center, size)
    caps = _effective_capacity(_resolve_capacity(capacity, level, size), level)
    rig_ = _rig(cameras)
    st = _setup(rig_, origin, size, float(pad), level, H, W)
    sat = _reused_sat(m)
    _check_empty(sat, cameras, allow_empty)
    _check_views(_root_diag(st.rects, sat, H, W), cameras, origin, size)
    # NumPy arguments go straight in: the aligned table is read in place (no device_put).
    vm, ngray = _core_fn(size, level, caps, H, W, False, rig_.distorted)(sat, *rig_.jax, st.origin32, st.pads)
    _check_result(vm, np.asarray(ngray), level, caps, origin, size, allow_empty)
    return vm


def carve_batch(masks, cameras: Sequence[Camera], *, level: int = 7, center=(0.0, 0.0, 0.0),
                size: float = 512.0, capacity=None, pad: float = 1.0, allow_empty: bool = False) -> VoxelModel:
    """:func:`carve` over frames of the same shapes: ``masks (B, N, H, W)`` -> a VoxelModel
    with a leading frame axis (take one with ``vm.frame(b)``); one vmapped computation.
    Errors name the frame index."""
    m, cameras, level, H, W = _check_inputs(masks, cameras, level, batched=True)
    origin, size = workspace_bounds(center, size)
    caps = _effective_capacity(_resolve_capacity(capacity, level, size), level)
    rig_ = _rig(cameras)
    st = _setup(rig_, origin, size, float(pad), level, H, W)
    sat = summed_area_tables(m)
    _check_empty(sat, cameras, allow_empty)
    for b in range(m.shape[0]):
        _check_views(_root_diag(st.rects, sat[b], H, W), cameras, origin, size, f"frame {b}: ")
    vm, ngray = _core_fn(size, level, caps, H, W, True, rig_.distorted)(sat, *rig_.jax, st.origin32, st.pads)
    ngray = np.asarray(ngray)
    for b in range(m.shape[0]):
        _check_result(vm.frame(b), ngray[b], level, caps, origin, size, allow_empty, f"frame {b}: ")
    return vm


# --------------------------------------------------------------------------- dense references


def _dense_core(sat, K, dist, R, t, origin, pads, *, size, level, H, W, chunk, distorted):
    _TRACES["dense"] += 1
    cams = (K, dist if distorted else None, R, t)
    sat_flat = sat.reshape(-1)
    n = 2 ** (level - 1)
    P = n ** 3
    ii = jnp.arange(P, dtype=jnp.int32)
    xyz = jnp.stack([ii // (n * n), (ii // n) % n, ii % n], -1)  # C order over [i, j, k]
    nchunk = -(-P // chunk)
    xyz = jnp.pad(xyz, ((0, nchunk * chunk - P), (0, 0))).reshape(nchunk, chunk, 3)
    col = jax.lax.map(lambda p: _classify_children(p, size / 2 ** level, origin, cams, pads[level][:, None],
                                                   sat_flat, H, W, origin[0] == origin[0]).T, xyz)
    col = col.reshape(-1, 8)[:P].reshape(n, n, n, 2, 2, 2)
    return (col != WHITE).transpose(0, 3, 1, 4, 2, 5).reshape(2 * n, 2 * n, 2 * n)


@functools.lru_cache(maxsize=16)
def _dense_fn(size, level, H, W, chunk, distorted):
    # The same compiler options as the octree: the two must round identically.
    return _jit(functools.partial(_dense_core, size=size, level=level, H=H, W=W, chunk=chunk,
                                  distorted=distorted))


def carve_dense(masks, cameras: Sequence[Camera], *, level: int = 7, center=(0.0, 0.0, 0.0),
                size: float = 512.0, pad: float = 1.0, chunk: int = 8192) -> jax.Array:
    """The plain dense JAX reference: every voxel of the finest grid is tested with the same
    octant test (no hierarchy). Returns the occupancy ``bool (2**L,)*3`` ``[i, j, k]`` along
    world x, y, z (a JAX array). Time grows as ``8**level`` (memory is chunked)."""
    m, cameras, level, H, W = _check_inputs(masks, cameras, level, batched=False)
    origin, size = workspace_bounds(center, size)
    rig_ = _rig(cameras)
    pads = _pads(rig_.np, origin, size, float(pad), level, H, W)
    sat = summed_area_tables(m)
    chunk = int(min(chunk, 8 ** (level - 1)))
    return _dense_fn(size, level, H, W, chunk, rig_.distorted)(
        jax.device_put(sat, may_alias=True), *rig_.jax, jnp.asarray(origin, jnp.float32), pads)


def carve_numpy(masks, cameras: Sequence[Camera], *, level: int = 7, center=(0.0, 0.0, 0.0),
                size: float = 512.0, pad: float = 1.0) -> np.ndarray:
    """A plain NumPy dense carve (the benchmark's peer; the same test in float64, so a
    voxel whose rectangle edge falls within rounding of a pixel boundary may differ from
    the float32 carvers): project the ``(2**L + 1)**3`` grid corners, take each voxel's
    rectangle, look it up in the summed-area tables. Returns ``bool (2**L,)*3``."""
    m, cameras, level, H, W = _check_inputs(masks, cameras, level, batched=False)
    origin, size = workspace_bounds(center, size)
    pads = _pads(_rig(cameras).np, origin, size, float(pad), level, H, W)[level]
    sat = summed_area_tables(m)
    n = 2 ** level
    h = size / n
    g = origin[:, None] + h * np.arange(n + 1)[None, :]  # (3, n + 1)
    occ = np.ones((n, n, n), bool)
    for v, cam in enumerate(cameras):
        K, d, R, t = (np.asarray(a, np.float64) for a in (cam.K, cam.dist, cam.R, cam.t))
        xc = (R[:, 0, None, None, None] * g[0][:, None, None] + R[:, 1, None, None, None] * g[1][None, :, None]
              + R[:, 2, None, None, None] * g[2][None, None, :] + t[:, None, None, None])
        z = xc[2]
        zs = np.maximum(z, _NEAR)
        x, y = xc[0] / zs, xc[1] / zs
        r2 = x * x + y * y
        radial = 1 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
        xd = x * radial + 2 * d[2] * x * y + d[3] * (r2 + 2 * x * x)
        yd = y * radial + d[2] * (r2 + 2 * y * y) + 2 * d[3] * x * y
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        vv = K[1, 1] * yd + K[1, 2]
        del xc, x, y, r2, radial, xd, yd

        def win(a, op):
            a = op(a[:-1], a[1:])
            a = op(a[:, :-1], a[:, 1:])
            return op(a[:, :, :-1], a[:, :, 1:])

        umin, umax, vmin, vmax = win(u, np.minimum), win(u, np.maximum), win(vv, np.minimum), win(vv, np.maximum)
        front = win(z, np.minimum) > _NEAR
        p = float(pads[v])
        x0 = np.where(front, np.clip(np.floor(umin - p + 0.5), 0, W), 0).astype(np.int64)
        x1 = np.where(front, np.clip(np.floor(umax + p + 0.5) + 1, 0, W), W).astype(np.int64)
        y0 = np.where(front, np.clip(np.floor(vmin - p + 0.5), 0, H), 0).astype(np.int64)
        y1 = np.where(front, np.clip(np.floor(vmax + p + 0.5) + 1, 0, H), H).astype(np.int64)
        S = sat[v]
        s = S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]
        occ &= s > 0
    return occ


# --------------------------------------------------------------------------- the command


def _format_table(vm, times=None) -> str:
    rows = vm.count_table()
    lines = [f"{'level':>5} {'edge mm':>8} {'black':>8} {'gray':>8} {'white':>8} {'capacity':>9}"]
    for r in rows:
        cap = "" if r["capacity"] is None else str(r["capacity"])
        lines.append(f"{r['level']:>5} {r['edge_mm']:>8g} {r['black']:>8} {r['gray']:>8} {r['white']:>8} {cap:>9}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m jaxhand.carve CAPTURE --level 7 --out voxels.ply``: carve one frame (or
    every frame with ``--all``) of a capture folder, print per-level counts and times and
    write the voxel mesh (PLY/OBJ/STL/GLB by extension; ``{frame}`` in ``--out`` is replaced
    by the frame name)."""
    p = argparse.ArgumentParser(prog="python -m jaxhand.carve",
                                description="Carve a capture's silhouettes into a voxel model (octree shape from "
                                            "silhouette), print per-level counts and times, write the voxel mesh.")
    p.add_argument("capture", help="capture folder (cameras.json + one folder of masks per camera)")
    p.add_argument("--level", type=int, default=7, help="finest octree level (default 7: 4 mm at 512 mm)")
    p.add_argument("--frame", default=None, help="frame name (default: the first)")
    p.add_argument("--all", action="store_true", help="carve every frame")
    p.add_argument("--center", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="workspace centre in mm (default: cameras.json's workspace, else 0 0 0)")
    p.add_argument("--size", type=float, default=None, help="workspace edge in mm (default: cameras.json's, else 512)")
    p.add_argument("--capacity", type=int, default=None, help="GRAY capacity of the last split level")
    p.add_argument("--mesh", choices=("boxes", "marching_cubes"), default="boxes")
    p.add_argument("--out", default=None, help="mesh file to write (e.g. voxels.ply)")
    a = p.parse_args(argv)

    from .errors import JaxhandError
    from . import io as jio

    try:
        cap = jio.read_capture(a.capture)
        ws = cap.workspace or {}
        center = a.center if a.center is not None else ws.get("center", (0.0, 0.0, 0.0))
        size = a.size if a.size is not None else ws.get("size", 512.0)
        frames = cap.frames if a.all else [a.frame if a.frame is not None else cap.frames[0]]
        for fr in frames:
            masks = cap.masks(fr)
            t0 = time.perf_counter()
            vm = carve(masks, cap.cameras, level=a.level, center=center, size=size, capacity=a.capacity)
            t1 = time.perf_counter()
            carve(masks, cap.cameras, level=a.level, center=center, size=size, capacity=a.capacity)
            t2 = time.perf_counter()
            print(f"frame {fr}: level {a.level}, voxel {vm.voxel_size:g} mm, {vm.n_occupied} occupied voxels; "
                  f"carve {1e3 * (t2 - t1):.2f} ms (first call {1e3 * (t1 - t0):.0f} ms incl. compile)")
            print(_format_table(vm))
            if a.out:
                out = a.out.replace("{frame}", str(fr))
                if len(frames) > 1 and "{frame}" not in a.out:
                    stem, dot, ext = out.rpartition(".")
                    out = f"{stem}_{fr}.{ext}" if dot else f"{out}_{fr}"
                mesh = vm.to_trimesh(a.mesh)
                ext = out.rpartition(".")[2].lower() or "ply"
                jio.write_bytes_atomic(out, mesh.export(file_type=ext))
                print(f"wrote {out} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    except JaxhandError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    # Run the package's copy of this module (``jaxhand`` imports it before ``-m`` runs this
    # file as __main__), so that there is one VoxelModel class and one set of caches.
    from jaxhand.carve import main as _main

    raise SystemExit(_main())
