"""The voxel model as a field the fitters can sample: inside test, distance, direction.

:func:`build_field` turns a :class:`~jaxhand.carve.VoxelModel` into a :class:`Field`: a
fixed-size cubic crop (``crop`` cells a side, the same shapes for every frame) centred on
the model, holding

* ``occ``: the occupancy of each cell (a cell is occupied when any model voxel in it is);
* ``sdf``: a signed distance at each cell centre (mm): outside, the distance from the
  centre to the nearest occupied cell centre minus half a cell; inside, minus the distance
  to the nearest empty cell centre minus half a cell. The zero crossing of its trilinear
  interpolation therefore runs through the faces between occupied and empty cells, i.e.
  along the voxel model's surface. It is exact at cell centres up to ``max_dist`` mm
  outside (the clamp beyond) and ``max_inside`` mm inside (by default 1.5 cells: the
  depth any reading of the fitters depends on, see :func:`build_field`).

The distance transform is the exact separable squared-EDT (Saito-Toriwaki / Felzenszwalb:
the first pass the 1-D distance on each line by doubling, the others min-plus windows),
each pass limited to a window of ``max_dist`` mm (exact within it, clamped beyond): its
cost follows the crop the hand occupies, not the 512 mm workspace. Everything is
jittable: the fitter may build the field inside its own ``jax.jit``.

Sampling (all jittable and differentiable in the points, cheap for a few thousand points):
:func:`field_distance` (trilinear; 0 inside unless ``signed``), :func:`field_inside` (the
cell containing the point is occupied), :func:`field_direction` (unit vector toward the
model: minus the normalised gradient of the distance; zero inside; toward the model's
centroid where the distance is clamped) and :func:`field_sample` (all three at once).
Points outside the crop read the crop's border (clamped distance when the crop holds the
model with its margin, see ``Field.truncated``).
"""

from __future__ import annotations

import functools
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .carve import BLACK, GRAY, VoxelModel, CHILD_BITS as _CHILD_BITS, unpack_codes as _unpack
from .errors import CarveError
from .program_cache import cached_jit
from .tracing import is_traced

__all__ = ["Field", "build_field", "field_distance", "field_inside", "field_direction", "field_sample",
           "field_value_and_grad", "default_crop"]

_BIG = 30000  # "no site within the window" in the int16 squared distances


class Field(eqx.Module):
    """A distance field on a ``(crop, crop, crop)`` grid of cubic cells.

    ``sdf``: ``(C, C, C)`` float32 signed distance at cell centres (mm, < 0 inside, clamped
    to ``[-max_inside, max_dist]``); ``occ``: ``(C, C, C)`` bool occupied cells; ``origin``:
    ``(3,)`` world position (mm) of the crop's minimum corner (cell ``[i, j, k]`` spans
    ``origin + cell * [i, j, k]`` to ``+ cell``); ``cell``: edge (mm, static); ``centroid``:
    ``(3,)`` mean of the occupied cell centres (mm; the crop centre for an empty model);
    ``truncated``: ``()`` bool, the model with its ``max_dist`` margin does not fit the crop
    (distances near the crop border are then too large); ``empty``: ``()`` bool.
    """

    sdf: jax.Array
    occ: jax.Array
    origin: jax.Array
    centroid: jax.Array
    truncated: jax.Array
    empty: jax.Array
    cell: float = eqx.field(static=True)
    max_dist: float = eqx.field(static=True)
    max_inside: float = eqx.field(static=True)

    @property
    def crop(self) -> int:
        return int(self.sdf.shape[-1])

    def centers(self) -> jax.Array:
        """``(C, C, C, 3)`` cell centres (mm)."""
        c = (jnp.arange(self.crop, dtype=jnp.float32) + 0.5) * self.cell
        g = jnp.stack(jnp.meshgrid(c, c, c, indexing="ij"), -1)
        return self.origin + g


def default_crop(cell: float, *, extent_mm: float = 384.0) -> int:
    """Default crop (cells a side) for cells of ``cell`` mm: ``extent_mm`` (a 250 mm hand
    box plus a 64 mm margin each side) rounded up to a multiple of 8."""
    return int(-(-math.ceil(extent_mm / cell) // 8) * 8)


# --------------------------------------------------------------------------- occupancy crop


def _occupied_lists(vm: VoxelModel):
    """Per level ``l`` (1..L): ``(coords (8 * cap, 3) int32, occupied (8 * cap,) bool)``."""
    out = []
    for lv in range(1, vm.level + 1):
        par = _unpack(vm.parents[lv - 1])  # (cap, 3)
        col = vm.colours[lv - 1]  # (8, cap)
        xyz = (2 * par[None, :, :] + jnp.asarray(_CHILD_BITS)[:, None, :]).reshape(-1, 3)
        occ = (col == BLACK) | ((col == GRAY) if lv == vm.level else False)
        out.append((xyz, occ.reshape(-1)))
    return out


def _bbox(lists, F):
    """Bounds (inclusive, cells at level F) of the occupied octants and whether any."""
    lo = jnp.full((3,), 2 ** 30, jnp.int32)
    hi = jnp.full((3,), -(2 ** 30), jnp.int32)
    for lv, (xyz, occ) in enumerate(lists, start=1):
        if lv <= F:
            a, b = xyz << (F - lv), ((xyz + 1) << (F - lv)) - 1
        else:
            a = b = xyz >> (lv - F)
        lo = jnp.minimum(lo, jnp.min(jnp.where(occ[:, None], a, 2 ** 30), axis=0))
        hi = jnp.maximum(hi, jnp.max(jnp.where(occ[:, None], b, -(2 ** 30)), axis=0))
    return lo, hi, jnp.all(hi >= lo)


def _scatter_true(grid, rel, ok):
    # 3-D indices on the 3-D grid: a flattened view makes XLA emit the producer of ``grid``
    # as one flat loop with per-cell index arithmetic (10x slower).
    S = grid.shape[0]
    inb = ok & jnp.all((rel >= 0) & (rel < S), axis=-1)
    rel = jnp.where(inb[:, None], rel, S)
    return grid.at[rel[:, 0], rel[:, 1], rel[:, 2]].set(True, mode="drop")


def _crop_occupancy(lists, o_F, F, C, pred):
    """Occupancy ``(C, C, C)`` at level F of the crop starting at cell ``o_F`` (3,), built
    coarse to fine: the grid of level l covers the crop, is upsampled x2 into level l + 1
    and receives that level's BLACK octants; octants finer than F land in their cell."""
    size_at = lambda lv: ((C - 1) >> (F - lv)) + 2
    # Per-level crop origins, computed once into a buffer: left in the fusions, XLA would
    # re-derive these scalars for every cell of the grids.
    offs = _materialise(pred, lambda o: jnp.stack([o >> (F - lv) for lv in range(F + 1)]), o_F)  # (F + 1, 3)
    grid = jnp.zeros((size_at(1),) * 3, bool)
    for lv in range(1, F + 1):
        if lv > 1:
            S = size_at(lv)
            up = jnp.broadcast_to(grid[:, None, :, None, :, None], (grid.shape[0], 2) * 3).reshape(
                (2 * grid.shape[0],) * 3)
            d = offs[lv] - 2 * offs[lv - 1]  # 0 or 1
            grid = jax.lax.dynamic_slice(up, (d[0], d[1], d[2]), (S, S, S))
        xyz, occ = lists[lv - 1]
        grid = _scatter_true(grid, xyz - offs[lv], occ)
    for lv in range(F + 1, len(lists) + 1):
        xyz, occ = lists[lv - 1]
        grid = _scatter_true(grid, (xyz >> (lv - F)) - offs[F], occ)
    return grid[:C, :C, :C]


# --------------------------------------------------------------------------- distance transform


def _materialise(pred, f, x):
    # A conditional's branch is a fusion boundary (``pred`` is true at run time but unknown
    # to the compiler): without it XLA fuses, e.g., the next pass's 2 W + 1 shifted reads
    # into this pass's and recomputes it (2 W + 1)**2 times.
    return jax.lax.cond(pred, f, lambda x: jax.tree.map(jnp.zeros_like, jax.eval_shape(f, x)), x)


def _fill(g, axis, n, fill):
    """A block of ``fill`` shaped as ``g`` but ``n`` cells long along ``axis``."""
    shape = list(g.shape)
    shape[axis] = n
    return jnp.full(shape, fill, g.dtype)


def _padded(g, axis, W, fill):
    """``g`` with ``W`` cells of ``fill`` before and after along ``axis``, as a concatenation
    that XLA fuses into the pass computing ``g`` (a ``pad`` is a copy of its own)."""
    blk = _fill(g, axis, W, fill)
    return jnp.concatenate([blk, g, blk], axis=axis)


def _minplus(gp, axis, W):
    """``out[x] = min_{|d| <= W} g[x + d] + d**2`` along ``axis`` (int16), from ``gp`` =
    ``g`` padded by ``W`` cells of ``_BIG`` along that axis (:func:`_padded`: sites outside
    the array count as absent); ``out`` has ``g``'s shape."""
    n = gp.shape[axis] - 2 * W
    out = jax.lax.slice_in_dim(gp, W, W + n, axis=axis)
    for d in range(1, W + 1):
        dd = jnp.int16(d * d)
        out = jnp.minimum(out, jax.lax.slice_in_dim(gp, W + d, W + d + n, axis=axis) + dd)
        out = jnp.minimum(out, jax.lax.slice_in_dim(gp, W - d, W - d + n, axis=axis) + dd)
    return jnp.minimum(out, _BIG)


def _shifted(g, s, axis, fill):
    """``g`` shifted by ``s`` cells along ``axis`` (``out[x] = g[x + s]``; ``fill`` beyond),
    as a slice and a concatenation, which XLA fuses into the consumer (a ``pad`` and a
    slice would be a copy each)."""
    n, a = g.shape[axis], abs(s)
    if a >= n:  # shifted out entirely (a window wider than the array)
        return _fill(g, axis, n, fill)
    blk = _fill(g, axis, a, fill)
    if s > 0:
        return jnp.concatenate([jax.lax.slice_in_dim(g, a, n, axis=axis), blk], axis=axis)
    return jnp.concatenate([blk, jax.lax.slice_in_dim(g, 0, n - a, axis=axis)], axis=axis)


def _line_distance(sites, axis, W, pred):
    """Distance (cells, int16) along ``axis`` to the nearest site on the cell's line, exact
    up to ``W`` (beyond: > ``W``). By doubling: after the step of shift ``s`` every distance
    below ``2 s`` is exact (the cell ``s`` nearer to its site has an exact distance by then,
    and its own plus ``s``), so ``ceil(log2(W + 1))`` steps of 3 reads replace one step of
    ``2 W + 1``; in ``uint8`` where the values fit (``W`` <= 50), ``int16`` beyond (the
    passes are bound by memory traffic; docs/speed.md has the figures)."""
    dt = jnp.uint8 if 5 * W + 4 <= 255 else jnp.int16
    far = dt(4 * W + 4)
    d = jnp.where(sites, dt(0), far)
    s = 1
    while s <= W:
        step = lambda d, s=s: jnp.minimum(d, jnp.minimum(_shifted(d, s, axis, far), _shifted(d, -s, axis, far))
                                          + dt(s))
        d = _materialise(pred, step, d)
        s *= 2
    return d


def _box_edt(sites, pred):
    """:func:`_sq_edt` with a one-cell window, the general passes' values exactly (``_BIG``
    where the 3 x 3 x 3 box holds no site): an offset of at most one cell is its own square,
    so each pass adds 1, in ``uint8`` until the last (half the traffic, one pass fewer)."""
    far = jnp.uint8(4)
    d = jnp.where(sites, jnp.uint8(0), far)
    box = lambda d, axis: jnp.minimum(d, jnp.minimum(_shifted(d, 1, axis, far), _shifted(d, -1, axis, far))
                                      + jnp.uint8(1))
    for axis in (0, 1):
        d = _materialise(pred, lambda d, axis=axis: box(d, axis), d)
    d = box(d, 2)
    return jnp.where(d < 4, d.astype(jnp.int16), jnp.int16(_BIG))


def _sq_edt(sites, W, pred):
    """Squared distance (cells^2, int16) from each cell centre to the nearest site, exact
    up to ``W`` cells (beyond: >= W**2 + 1 or ``_BIG``). The first pass (binary sites, axis
    0) is the 1-D distance on each line (:func:`_line_distance`), squared; the others are
    min-plus passes. A one-cell window (the inside's default) is :func:`_box_edt`."""
    if W == 1:
        return _box_edt(sites, pred)
    d = _line_distance(sites, 0, W, pred)
    g = _materialise(pred, lambda d: _padded(jnp.where(d <= W, d.astype(jnp.int16) ** 2, jnp.int16(_BIG)), 1, W,
                                             _BIG), d)
    g = _materialise(pred, lambda g: _padded(_minplus(g, 1, W), 2, W, _BIG), g)
    return _materialise(pred, lambda g: _minplus(g, 2, W), g)


def _field_core(vm: VoxelModel, center=None, *, F, C, Wo, Wi, max_dist, max_inside):
    cell = vm.size / 2 ** F
    lists = _occupied_lists(vm)
    lo, hi, any_occ = _bbox(lists, F)
    centre = jnp.where(any_occ, (lo + hi + 1) // 2, 2 ** (F - 1))
    if center is not None:  # the caller knows where the hand is (e.g. a forearm runs off)
        centre = jnp.floor((center - vm.origin) / cell).astype(jnp.int32)
    o_F = (centre - C // 2).astype(jnp.int32)
    pred = vm.origin[0] == vm.origin[0]  # true at run time (finite origin), unknown to XLA
    occ = _crop_occupancy(lists, o_F, F, C, pred)
    d_out = jnp.sqrt(_sq_edt(occ, Wo, pred).astype(jnp.float32))
    d_in = jnp.sqrt(_sq_edt(~occ, Wi, pred).astype(jnp.float32))
    sdf = jnp.where(occ, -(d_in - 0.5) * cell, (d_out - 0.5) * cell)
    sdf = jnp.clip(sdf, -max_inside, max_dist).astype(jnp.float32)
    origin = vm.origin + o_F.astype(jnp.float32) * cell
    # Centroid of the occupied cells (the fallback target of far points).
    ii = (jnp.arange(C, dtype=jnp.float32) + 0.5)
    w = occ.astype(jnp.float32)
    n = jnp.sum(w)
    cx = jnp.sum(w.sum((1, 2)) * ii)
    cy = jnp.sum(w.sum((0, 2)) * ii)
    cz = jnp.sum(w.sum((0, 1)) * ii)
    cen_cells = jnp.where(n > 0, jnp.stack([cx, cy, cz]) / jnp.maximum(n, 1.0), C / 2.0)
    m_cells = int(math.ceil(max_dist / cell))
    truncated = any_occ & (jnp.any(lo - o_F < m_cells) | jnp.any(o_F + C - 1 - hi < m_cells))
    return Field(sdf, occ, origin, origin + cen_cells * cell, truncated, ~any_occ,
                 cell=float(cell), max_dist=float(max_dist), max_inside=float(max_inside))


def _field_any(vm, center=None, **kw):
    core = functools.partial(_field_core, **kw)
    if vm.batch_shape:  # frames one after the other: keeps each frame's passes unfused
        if center is None:
            return jax.lax.map(core, vm)
        return jax.lax.map(lambda a: core(*a), (vm, jnp.broadcast_to(center, vm.batch_shape + (3,))))
    return core(vm, center)


def _field_arrays(vm, center, F, C, Wo, Wi, max_dist, max_inside):
    """:func:`_field_any`'s field as its arrays (the program store keeps tuples of arrays;
    the static fields come back from the arguments)."""
    f = _field_any(vm, center, F=F, C=C, Wo=Wo, Wi=Wi, max_dist=max_dist, max_inside=max_inside)
    return f.sdf, f.occ, f.origin, f.centroid, f.truncated, f.empty


#: The eager field build, kept in the program store (:mod:`jaxhand.program_cache`): a second
#: process skips its tracing and lowering (~0.45 s of the README command's second run).
#: XLA's default options (the classic emitters ran it ~2x slower).
_field_stored = cached_jit(_field_arrays, static_argnames=("F", "C", "Wo", "Wi", "max_dist", "max_inside"))


def _window(clamp_mm: float, cell: float) -> int:
    """The transform's window (cells) for a clamp of ``clamp_mm``: a value is clamped once
    its distance ``d`` (cells, centre to centre) reaches ``m = clamp / cell + 0.5``, and a
    window of ``W`` is exact for every ``d < W + 1`` (the nearest site of such a cell lies
    within ``W`` on every axis) and never below the truth beyond, so ``W = ceil(m) - 1``
    gives the same field as any wider window (the inside's default: one cell)."""
    return max(1, int(math.ceil(clamp_mm / cell + 0.5)) - 1)


def build_field(vm: VoxelModel, *, level: int | None = None, crop: int | None = None,
                max_dist: float = 64.0, max_inside: float | None = None, cell_mm: float | None = None,
                center=None) -> Field:
    """The distance field of a voxel model (see the module docstring).

    ``level``: the field's resolution level (cell = ``vm.size / 2**level``; default
    ``min(vm.level, 8)``, i.e. the model's own voxels down to 2 mm for the 512 mm root: a
    level 9 model is reduced to 2 mm cells, a cell being occupied when any of its voxels
    is); ``crop``: cells a side (default :func:`default_crop`, 96 at 4 mm, 192 at 2 mm =
    384 mm); ``max_dist`` / ``max_inside``:
    clamps (mm) outside / inside. ``cell_mm`` is an alternative to ``level``.

    ``max_inside`` defaults to 1.5 cells (6 mm at level 7), the depth of the cells next to
    the surface. Every reader in jaxhand uses the positive part of the distance only (the
    ``lm`` outside rows, the penalty, the paper's direction, which is zero in occupied
    cells), and a point whose trilinear value is positive has an empty cell among its 8
    corners, so each occupied corner lies within sqrt(3) cells of an empty one: its value
    is exact under this clamp. The fits are therefore the same as with a deeper clamp
    (tested); the inside transform's windows are 1 cell instead of 4 (7 at level 8).
    Pass a larger ``max_inside`` for true depths inside the model.
    ``center``: world point (mm) the crop is centred on (default: the centre of the
    model's bounding box). Give the hand's expected centre when the model holds more than
    the hand (a forearm entering from the border): the crop then stays on the hand, the
    forearm runs off its border (``truncated`` is set, without a warning).

    Jittable: called inside ``jax.jit`` it traces inline (the model's level, capacities and
    workspace size are static fields, so the shapes are known); called eagerly it runs one
    cached jitted computation per static configuration and warns when the model does not
    fit the crop with its margin (``Field.truncated``). A batched model (from
    ``carve_batch``) gives a batched field.
    """
    if not isinstance(vm, VoxelModel):
        raise CarveError(f"build_field: expected a VoxelModel, got {type(vm).__name__}")
    if cell_mm is not None:
        if level is not None:
            raise CarveError("build_field: pass level or cell_mm, not both")
        level = int(round(math.log2(vm.size / float(cell_mm))))
    F = min(vm.level, 8) if level is None else int(level)
    if not 1 <= F <= vm.level:
        raise CarveError(f"build_field: level must be in 1..{vm.level} (the model's level), got {level}")
    cell = vm.size / 2 ** F
    if max_inside is None:
        max_inside = 1.5 * cell
    if not (max_dist > 0 and max_inside > 0):
        raise CarveError(f"build_field: max_dist and max_inside must be > 0 mm, got {max_dist}, {max_inside}")
    C = default_crop(cell) if crop is None else int(crop)
    if C < 8:
        raise CarveError(f"build_field: crop must be >= 8 cells, got {crop}")
    kw = dict(F=F, C=C, Wo=_window(max_dist, cell), Wi=_window(max_inside, cell),
              max_dist=float(max_dist), max_inside=float(max_inside))
    if center is not None:
        # Checked in NumPy where it is concrete (eager jnp operations are a dispatch each).
        center = jnp.asarray(center, jnp.float32) if is_traced(center) else np.asarray(center, np.float32)
        if center.shape != (3,) or not (is_traced(center) or bool(np.all(np.isfinite(center)))):
            raise CarveError(f"build_field: center must be a finite (3,) point in mm, got {center}")
    if is_traced(vm.origin):
        return _field_any(vm, center, **kw)
    field = Field(*_field_stored(vm, center, **kw), cell=float(cell), max_dist=float(max_dist),
                  max_inside=float(max_inside))
    if center is None and np.any(np.asarray(field.truncated)):
        warnings.warn(f"build_field: the voxel model with a {max_dist:g} mm margin does not fit the "
                      f"{C} x {cell:g} mm = {C * cell:g} mm crop; distances near the crop border are "
                      "over-estimated (pass a larger crop=)", RuntimeWarning, stacklevel=2)
    return field


# --------------------------------------------------------------------------- sampling


_CORNERS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]


def _check_field(field, pts, what):
    if not isinstance(field, Field):
        raise CarveError(f"{what}: expected a Field, got {type(field).__name__}")
    if field.sdf.ndim != 3:
        raise CarveError(f"{what}: this Field holds several frames; sample one with jax.vmap or "
                         "jax.tree.map(lambda x: x[b], field)")
    pts = jnp.asarray(pts, jnp.float32)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise CarveError(f"{what}: points must have shape (..., 3), got {pts.shape}")
    return pts


def field_value_and_grad(field: Field, pts):
    """The signed distance (mm) at points ``(..., 3)`` (trilinear in the cell-centre values,
    negative inside; not clamped at 0 as :func:`field_distance` is) and its analytic
    gradient (mm/mm) ``(..., 3)``, in one pass of 8 look-ups a point. Outside the crop the
    coordinates are clamped to its border cells (gradient 0 across). Not jitted and not
    checked (inlined by the caller's ``jit``: the ``lm`` residuals' explicit Jacobian
    uses it); the gradient equals ``jax.grad`` of ``field_distance(..., signed=True)``."""
    C = field.crop
    q = (pts - field.origin) / field.cell - 0.5  # cell-centre coordinates
    qc = jnp.clip(q, 0.0, C - 1.0)
    i0 = jnp.clip(jnp.floor(qc).astype(jnp.int32), 0, C - 2)
    f = qc - i0.astype(jnp.float32)
    base = (i0[..., 0] * C + i0[..., 1]) * C + i0[..., 2]
    flat = field.sdf.reshape(-1)
    v = {c: flat.at[base + (c[0] * C + c[1]) * C + c[2]].get(mode="promise_in_bounds") for c in _CORNERS}
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    lerp = lambda a, b, t: a + (b - a) * t
    c00 = lerp(v[0, 0, 0], v[0, 0, 1], fz)
    c01 = lerp(v[0, 1, 0], v[0, 1, 1], fz)
    c10 = lerp(v[1, 0, 0], v[1, 0, 1], fz)
    c11 = lerp(v[1, 1, 0], v[1, 1, 1], fz)
    c0, c1 = lerp(c00, c01, fy), lerp(c10, c11, fy)
    val = lerp(c0, c1, fx)
    gx = c1 - c0
    gy = lerp(c01 - c00, c11 - c10, fx)
    gz = lerp(lerp(v[0, 0, 1] - v[0, 0, 0], v[0, 1, 1] - v[0, 1, 0], fy),
              lerp(v[1, 0, 1] - v[1, 0, 0], v[1, 1, 1] - v[1, 1, 0], fy), fx)
    inside_crop = (q >= 0.0) & (q <= C - 1.0)
    grad = jnp.where(inside_crop, jnp.stack([gx, gy, gz], -1), 0.0) / field.cell
    return val, grad


def _inside(field, pts):
    C = field.crop
    idx = jnp.floor((pts - field.origin) / field.cell).astype(jnp.int32)
    ok = jnp.all((idx >= 0) & (idx < C), axis=-1)
    idx = jnp.clip(idx, 0, C - 1)
    flat = (idx[..., 0] * C + idx[..., 1]) * C + idx[..., 2]
    return ok & field.occ.reshape(-1).at[flat].get(mode="promise_in_bounds")


def _direction(field, pts, grad, inside):
    g2 = jnp.sum(grad * grad, axis=-1, keepdims=True)
    to_c = field.centroid - pts
    c2 = jnp.sum(to_c * to_c, axis=-1, keepdims=True)
    # NaN-safe normalisations (double where): no NaN in values or in gradients.
    big = g2 > 1e-8
    d_grad = -grad / jnp.sqrt(jnp.where(big, g2, 1.0))
    d_cen = to_c / jnp.sqrt(jnp.where(c2 > 1e-12, c2, 1.0))
    d = jnp.where(big, d_grad, jnp.where(c2 > 1e-12, d_cen, 0.0))
    return jnp.where(inside[..., None], 0.0, d)


@functools.partial(jax.jit, static_argnames=("signed",))
def _distance_jit(field, pts, signed):
    val, _ = field_value_and_grad(field, pts)
    return val if signed else jnp.maximum(val, 0.0)


@jax.jit
def _inside_jit(field, pts):
    return _inside(field, pts)


@jax.jit
def _direction_jit(field, pts):
    _, grad = field_value_and_grad(field, pts)
    return _direction(field, pts, grad, _inside(field, pts))


@functools.partial(jax.jit, static_argnames=("signed",))
def _sample_jit(field, pts, signed):
    val, grad = field_value_and_grad(field, pts)
    inside = _inside(field, pts)
    return (val if signed else jnp.maximum(val, 0.0)), _direction(field, pts, grad, inside), inside


# The public samplers are jitted (a few fused kernels when called eagerly; inlined when
# called inside the caller's jit).


def field_distance(field: Field, pts, *, signed: bool = False) -> jax.Array:
    """Distance (mm) of points ``(..., 3)`` to the voxel model, trilinear in the cell-centre
    values: 0 inside (``signed``: negative inside, down to ``-max_inside``), positive
    outside, clamped at ``max_dist``. Differentiable in ``pts`` almost everywhere."""
    return _distance_jit(field, _check_field(field, pts, "field_distance"), bool(signed))


def field_inside(field: Field, pts) -> jax.Array:
    """Whether each point ``(..., 3)`` lies in an occupied cell of the field (bool)."""
    return _inside_jit(field, _check_field(field, pts, "field_inside"))


def field_direction(field: Field, pts) -> jax.Array:
    """Unit direction ``(..., 3)`` from each point toward the voxel model (the paper's
    attraction force): minus the normalised gradient of the distance; zero for points
    inside (:func:`field_inside`); toward the model's centroid where the distance is flat
    (beyond ``max_dist``)."""
    return _direction_jit(field, _check_field(field, pts, "field_direction"))


def field_sample(field: Field, pts, *, signed: bool = False):
    """``(distance (...), direction (..., 3), inside (...))`` in one pass (8 + 1 look-ups
    a point); the same values as the three functions."""
    return _sample_jit(field, _check_field(field, pts, "field_sample"), bool(signed))
