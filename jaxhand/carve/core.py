"""The jitted octree carve: one XLA computation per static configuration (views, image
size, level, capacities), from summed-area tables to a :class:`VoxelModel`.

What it holds: :func:`carve_core` (the level loop: a batched head, then compaction of the
GRAY octants into fixed-capacity lists and a chunked classification per level),
:func:`core_function` (its jitted, optionally vmapped form, cached per configuration) and
the XLA CPU options every carving core compiles with (:func:`jit_cpu`). What it does not
hold: the octant test (:mod:`jaxhand.carve.octant`), input checks and the overflow report
(:mod:`jaxhand.carve.checks`), or the dense reference's core (:mod:`jaxhand.carve.dense`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..cpu_options import VOXEL_OPTIONS, jit_kwargs
from ..program_cache import cached_jit
from .capacity import HEAD_LEVELS
from .octant import classify_children, classify_level
from .voxels import CHILD_BITS, GRAY, UNUSED, VoxelModel, pack_codes, unpack_codes

__all__ = ["carve_core", "core_function", "jit_cpu"]


@functools.lru_cache(maxsize=None)
def _head_layout(s):
    """All octants of levels ``0..s-1`` in Morton order (each level's list is its parents'
    children in order): ``(coords (P, 3) int32, level (P,) int32, offsets)``."""
    coords = [np.zeros((1, 3), np.int32)]
    for _ in range(1, s):
        coords.append((2 * coords[-1][:, None, :] + CHILD_BITS[None]).reshape(-1, 3))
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
    child = pack_codes(2 * xyz[None, :, :] + jnp.asarray(CHILD_BITS)[:, None, :])
    codes = jnp.zeros((cap,), jnp.int32).at[pos.reshape(-1)].set(child.reshape(-1), mode="drop")
    return codes, jnp.sum(per)


def _carve_head(s, size, origin, cams, pads, sat_flat, H, W, pred):
    """Levels ``1..s``: every octant of levels ``0..s-1`` is split in one batch. Because a
    child's rectangle lies in its parent's, an octant below a WHITE (BLACK) one is WHITE
    (BLACK) too, so keeping the children of GRAY octants only gives exactly the
    level-by-level octree. Returns ``(parents, colours, last level's octants (8**(s-1), 3))``."""
    hxyz, hlv, offs = _head_layout(s)
    # Padded to a power of two: XLA CPU recovers multi-indices by division, cheap then.
    npad = 1 << int(math.ceil(math.log2(len(hxyz))))
    pxyz = np.concatenate([hxyz, np.zeros((npad - len(hxyz), 3), np.int32)])
    plv = np.concatenate([hlv, np.zeros(npad - len(hlv), np.int32)])
    h = jnp.asarray(size / 2.0 ** (plv + 1), jnp.float32)
    col = classify_children(jnp.asarray(pxyz), h, origin, cams, pads[jnp.asarray(plv) + 1].T, sat_flat, H, W, pred)
    out_par, out_col = [], []
    parent_gray = jnp.ones((1,), bool)
    for lv in range(1, s + 1):
        c = jnp.where(parent_gray[None, :], col[:, offs[lv - 1]:offs[lv]], jnp.int8(UNUSED))  # (8, 8**(lv-1))
        out_par.append(jnp.asarray(pack_codes(hxyz[offs[lv - 1]:offs[lv]])))
        out_col.append(c)
        parent_gray = (c == GRAY).T.reshape(-1)  # level-lv octants in Morton order
    return out_par, out_col, jnp.asarray(hxyz[offs[s - 1]:offs[s]])


def carve_core(sat, K, dist, R, t, origin, pads, *, size, level, capacity, H, W, head, distorted):
    """The octree of one frame: ``sat (N, H + 1, W + 1)`` int32 summed-area tables, the
    stacked cameras ``K, dist, R, t`` (float32, leading view axis), ``origin (3,)`` float32
    (mm), ``pads (level + 1, N)`` px; static: the workspace edge ``size`` (mm), ``level``,
    the GRAY ``capacity`` per level, the image size, the ``head`` levels carved in one
    batch, and whether any camera is ``distorted``. Returns ``(VoxelModel, ngray (level,))``,
    ``ngray`` the true GRAY count of each compacted level (the overflow check reads it)."""
    cams = (K, dist if distorted else None, R, t)
    sat_flat = sat.reshape(-1)
    pred = origin[0] == origin[0]  # true at run time (origin is finite), unknown to XLA
    ngray = [jnp.int32(0)] * level
    s = min(head, level)
    out_par, out_col, xyz = _carve_head(s, size, origin, cams, pads, sat_flat, H, W, pred)
    gray = out_col[-1] == GRAY
    for lv in range(s + 1, level + 1):
        parents, n_par = _compact(gray, xyz, capacity[lv - 1])
        ngray[lv - 1] = n_par
        n_par = jnp.minimum(n_par, capacity[lv - 1])
        colour = classify_level(parents, n_par, size / 2 ** lv, origin, cams, pads[lv][:, None],
                                sat_flat, H, W, pred)
        out_par.append(parents)
        out_col.append(colour)
        gray, xyz = colour == GRAY, unpack_codes(parents)
    vm = VoxelModel(tuple(out_par), tuple(out_col), origin, size=size, level=level, capacity=tuple(capacity))
    return vm, jnp.stack(ngray).astype(jnp.int32)


def jit_cpu(f):
    """``jax.jit(f)`` with :data:`jaxhand.cpu_options.VOXEL_OPTIONS` where the backend is the
    CPU and this jaxlib accepts them. The octree (through the program store, :func:`core_function`) and the
    dense reference both compile with them, so that the two round identically."""
    return jax.jit(f, **jit_kwargs(VOXEL_OPTIONS))


def _carve_arrays(sat, K, dist, R, t, origin, pads, *, size, level, capacity, H, W, head, distorted, batched):
    """:func:`carve_core` (mapped over a leading frame axis of ``sat`` when ``batched``) as
    plain arrays: ``(parents, colours, ngray)``, what the program store
    (:mod:`jaxhand.program_cache`) can keep; :func:`core_function` makes the model of them."""
    def one(sat_b):
        vm, ngray = carve_core(sat_b, K, dist, R, t, origin, pads, size=size, level=level, capacity=capacity,
                               H=H, W=W, head=head, distorted=distorted)
        return vm.parents, vm.colours, ngray

    return jax.vmap(one)(sat) if batched else one(sat)


_carve_arrays.__name__ = carve_core.__name__  # JAX's trace events (trace_count) name the core


#: :func:`_carve_arrays` jitted with :data:`jaxhand.cpu_options.VOXEL_OPTIONS` (where accepted,
#: chosen on first use) and kept in the program store, so that a second process loads the traced carve
#: instead of tracing it.
_stored_core = cached_jit(_carve_arrays, static_argnames=("size", "level", "capacity", "H", "W", "head", "distorted",
                                                          "batched"), cpu_options=VOXEL_OPTIONS)


@functools.lru_cache(maxsize=64)
def core_function(size, level, capacity, H, W, batched, distorted):
    """The jitted :func:`carve_core` for one static configuration (cached): ``(sat, K, dist,
    R, t, origin, pads) -> (VoxelModel, ngray)``; ``batched`` maps it over a leading frame
    axis of the tables (cameras and workspace shared; the model's origin is repeated per
    frame, as ``vmap`` gives it)."""
    f = _stored_core
    capacity = tuple(int(c) for c in capacity)

    def run(sat, K, dist, R, t, origin, pads):
        parents, colours, ngray = f(sat, K, dist, R, t, origin, pads, size=size, level=level, capacity=capacity,
                                    H=H, W=W, head=HEAD_LEVELS, distorted=distorted, batched=batched)
        o = jax.device_put(origin)  # one transfer (jnp.asarray would stage a conversion)
        if batched:
            o = jnp.broadcast_to(o, (ngray.shape[0], 3))
        vm = VoxelModel(tuple(parents), tuple(colours), o, size=size, level=level, capacity=capacity)
        return vm, ngray

    return run
