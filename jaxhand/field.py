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

A crop of more than 128 cells (level 8's 192) is held as a 128-cell near grid and the
whole crop at twice the cell around it, blended over the near grid's outer cells
(``near``, see :func:`build_field`: a quarter of the build time). The transform
(:mod:`jaxhand.edt`) is the exact separable squared EDT, each pass limited to a window of
``max_dist`` mm: its cost follows the crop, not the 512 mm workspace. Everything is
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

from .carve import VoxelModel
from .carve.crop import crop_occupancy, occupied_bounds, occupied_lists
from . import edt as _edt
from .cpu_options import VOXEL_OPTIONS
from .errors import CarveError
from .program_cache import cached_jit
from .tracing import is_traced

__all__ = ["Field", "build_field", "field_distance", "field_inside", "field_direction", "field_sample",
           "field_value_and_grad", "default_crop", "default_near", "NEAR_MAX", "MIN_NEAR"]


class Field(eqx.Module):
    """A distance field on cubic cells: a near grid at the field's resolution and, where the
    crop is larger than it, the whole crop at the next coarser level around it.

    ``sdf``: ``(N, N, N)`` float32 signed distance at the near grid's cell centres (mm,
    < 0 inside, clamped to ``[-max_inside, max_dist]``); ``occ``: ``(N, N, N)`` bool
    occupied cells; ``origin``: ``(3,)`` world position (mm) of the near grid's minimum
    corner (cell ``[i, j, k]`` spans ``origin + cell * [i, j, k]`` to ``+ cell``);
    ``cell``: edge (mm, static). ``far_sdf``, ``far_occ``, ``far_origin``: the same for
    the far grid (``crop / 2`` cells a side of ``far_cell = 2 * cell`` mm; ``far_cell`` is
    0 and the far arrays are placeholders ``(1, 1, 1)`` when the near grid is the whole
    crop). ``centroid``: ``(3,)`` mean of the occupied cell centres (mm; the crop centre
    for an empty model); ``truncated``: ``()`` bool, the model with its ``max_dist``
    margin does not fit the crop (distances near the crop border are then too large);
    ``empty``: ``()`` bool.
    """

    sdf: jax.Array
    occ: jax.Array
    origin: jax.Array
    centroid: jax.Array
    truncated: jax.Array
    empty: jax.Array
    far_sdf: jax.Array
    far_occ: jax.Array
    far_origin: jax.Array
    cell: float = eqx.field(static=True)
    max_dist: float = eqx.field(static=True)
    max_inside: float = eqx.field(static=True)
    far_cell: float = eqx.field(static=True, default=0.0)

    @property
    def near(self) -> int:
        """Cells a side of the near (full-resolution) grid."""
        return int(self.sdf.shape[-1])

    @property
    def crop(self) -> int:
        """Cells a side (at ``cell``) of the whole crop the field covers."""
        return 2 * int(self.far_sdf.shape[-1]) if self.far_cell else self.near

    def centers(self) -> jax.Array:
        """``(N, N, N, 3)`` the near grid's cell centres (mm)."""
        c = (jnp.arange(self.near, dtype=jnp.float32) + 0.5) * self.cell
        g = jnp.stack(jnp.meshgrid(c, c, c, indexing="ij"), -1)
        return self.origin + g


def default_crop(cell: float, *, extent_mm: float = 384.0) -> int:
    """Default crop (cells a side) for cells of ``cell`` mm: ``extent_mm`` (a 250 mm hand
    box plus a 64 mm margin each side) rounded up to a multiple of 8."""
    return int(-(-math.ceil(extent_mm / cell) // 8) * 8)


#: The largest near grid by default (cells a side; 256 mm at level 8's 2 mm): a larger
#: crop (level 8's 192 cells) is held on two grids. The transform's cost grows faster than
#: its cells past it (the passes outgrow the caches): at level 8 the 192-cell grid took
#: 4-5x the time of a 128-cell one (docs/speed.md).
NEAR_MAX = 128

#: Cells (of the near grid) over which a two-grid field's value passes from the near grid
#: to the far one, inward from the near grid's outermost cell centres.
BLEND = 4

#: The smallest near grid (cells a side): a blend on each side and a cell between.
MIN_NEAR = 2 * BLEND + 2


def default_near(crop: int, level: int) -> int:
    """The default near grid (cells a side) of a ``crop`` at ``level``: the whole crop up
    to :data:`NEAR_MAX` cells (one grid), else :data:`NEAR_MAX` (two grids; an odd crop or
    level 1 keeps one)."""
    return NEAR_MAX if crop > NEAR_MAX and crop % 2 == 0 and level >= 2 else crop


def _far_cell(cell: float, N: int, C: int) -> float:
    """The far grid's cell (mm) of a crop of ``C`` cells with a near grid of ``N``: twice the
    cell on two grids, 0.0 (no far grid) on one."""
    return float(2 * cell) if N < C else 0.0


def _window(clamp_mm: float, cell: float) -> int:
    """The transform's window (cells) for a clamp of ``clamp_mm``: a value is clamped once
    its distance ``d`` (cells, centre to centre) reaches ``m = clamp / cell + 0.5``, and a
    window of ``W`` is exact for every ``d < W + 1`` (the nearest site of such a cell lies
    within ``W`` on every axis) and never below the truth beyond, so ``W = ceil(m) - 1``
    gives the same field as any wider window (the inside's default: one cell)."""
    return max(1, int(math.ceil(clamp_mm / cell + 0.5)) - 1)


def _grid(lists, centre, F, C, cell, max_dist, max_inside, pred, half=None):
    """One grid of ``C`` cells a side at level ``F`` (cells of ``cell`` mm) centred on cell
    ``centre``: its occupancy, signed distances (mm, each transform's window that of its
    clamp, :func:`_window`) and first cell ``o`` (level-F cells). Outside, the distance to
    the nearest occupied centre less ``half`` (default half a cell)."""
    o = (centre - C // 2).astype(jnp.int32)
    occ = crop_occupancy(lists, o, F, C, pred)
    d_out = jnp.sqrt(_edt.sq_edt(occ, _window(max_dist, cell), pred).astype(jnp.float32))
    d_in = jnp.sqrt(_edt.sq_edt(~occ, _window(max_inside, cell), pred).astype(jnp.float32))
    half = 0.5 * cell if half is None else half
    sdf = jnp.where(occ, -(d_in - 0.5) * cell, d_out * cell - half)
    return occ, jnp.clip(sdf, -max_inside, max_dist).astype(jnp.float32), o


def _centroid_cells(occ):
    """Mean of the occupied cell centres (cells; the grid's centre when none)."""
    C = occ.shape[0]
    ii = (jnp.arange(C, dtype=jnp.float32) + 0.5)
    w = occ.astype(jnp.float32)
    n = jnp.sum(w)
    cx = jnp.sum(w.sum((1, 2)) * ii)
    cy = jnp.sum(w.sum((0, 2)) * ii)
    cz = jnp.sum(w.sum((0, 1)) * ii)
    return jnp.where(n > 0, jnp.stack([cx, cy, cz]) / jnp.maximum(n, 1.0), C / 2.0)


def _field_core(vm: VoxelModel, center=None, *, F, C, N, max_dist, max_inside):
    cell = vm.size / 2 ** F
    lists = occupied_lists(vm)
    lo, hi, any_occ = occupied_bounds(lists, F)
    centre = jnp.where(any_occ, (lo + hi + 1) // 2, 2 ** (F - 1))
    if center is not None:  # the caller knows where the hand is (e.g. a forearm runs off)
        centre = jnp.floor((center - vm.origin) / cell).astype(jnp.int32)
    pred = vm.origin[0] == vm.origin[0]  # true at run time (finite origin), unknown to XLA
    occ, sdf, o_N = _grid(lists, centre, F, N, cell, max_dist, max_inside, pred)
    origin = vm.origin + o_N.astype(jnp.float32) * cell
    if N == C:  # one grid: the near grid is the whole crop
        far_sdf, far_occ, far_origin, o_ext = jnp.zeros((1, 1, 1), jnp.float32), jnp.zeros((1, 1, 1), bool), origin, o_N
        centroid = origin + _centroid_cells(occ) * cell
    else:  # the crop at the next coarser level, around the near grid
        # Outside, less half a near cell (not half a far one): a far cell is occupied when
        # any of its near cells is, so its faces lie up to a near cell outward of the near
        # grid's surface; the far values then err by -1.5..+0.9 mm, not -2.5..0 (docs/carving.md).
        far_occ, far_sdf, o_far = _grid(lists, centre >> 1, F - 1, C // 2, 2 * cell, max_dist, max_inside, pred,
                                        half=0.5 * cell)
        far_origin = vm.origin + o_far.astype(jnp.float32) * (2 * cell)
        o_ext = 2 * o_far
        centroid = far_origin + _centroid_cells(far_occ) * (2 * cell)
    m_cells = int(math.ceil(max_dist / cell))
    truncated = any_occ & (jnp.any(lo - o_ext < m_cells) | jnp.any(o_ext + C - 1 - hi < m_cells))
    return Field(sdf, occ, origin, centroid, truncated, ~any_occ, far_sdf, far_occ, far_origin,
                 cell=float(cell), max_dist=float(max_dist), max_inside=float(max_inside),
                 far_cell=_far_cell(cell, N, C))


def _field_any(vm, center=None, **kw):
    core = functools.partial(_field_core, **kw)
    if vm.batch_shape:  # frames one after the other: keeps each frame's passes unfused
        if center is None:
            return jax.lax.map(core, vm)
        return jax.lax.map(lambda a: core(*a), (vm, jnp.broadcast_to(center, vm.batch_shape + (3,))))
    return core(vm, center)


_STATIC = ("F", "C", "N", "max_dist", "max_inside")
_ARRAYS = ("sdf", "occ", "origin", "centroid", "truncated", "empty", "far_sdf", "far_occ", "far_origin")


def _field_arrays(vm, center, F, C, N, max_dist, max_inside):
    """:func:`_field_any`'s field as its arrays (the program store keeps tuples of arrays;
    the static fields come back from the arguments)."""
    f = _field_any(vm, center, F=F, C=C, N=N, max_dist=max_dist, max_inside=max_inside)
    return tuple(getattr(f, k) for k in _ARRAYS)


#: The eager field build, kept in the program store (:mod:`jaxhand.program_cache`): a second
#: process skips its tracing and lowering (~0.45 s of the README command's second run).
#: Compiled with the voxel stages' CPU options (:data:`jaxhand.cpu_options.VOXEL_OPTIONS`).
_field_stored = cached_jit(_field_arrays, static_argnames=_STATIC, cpu_options=VOXEL_OPTIONS)


def build_field(vm: VoxelModel, *, level: int | None = None, crop: int | None = None,
                max_dist: float = 64.0, max_inside: float | None = None, cell_mm: float | None = None,
                center=None, near: int | None = None) -> Field:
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
    ``near``: cells a side of the grid held at the field's resolution, at most (default
    :func:`default_near`: the whole crop up to 128 cells, i.e. one grid at level 7 and
    coarser; 128 of level 8's 192). A ``near`` smaller than the crop makes a two-grid
    field: the near grid, centred as the crop, and the whole crop at twice the cell
    (``far_*``; the crop must be even; ``near=crop`` keeps one grid). Sampling reads the
    near grid, blended into the far one over its outer :data:`BLEND` cells, and the far
    grid beyond; each is the exact EDT of its own occupancy, so the values deeper than the
    blend are the one-grid field's where the model lies in the near grid, and within about
    a far cell of them elsewhere (the far grid's outside values are measured half a near
    cell short of the nearest occupied centre, see docs/carving.md). The level 8 build
    takes about a quarter of the time, a sampling of a few thousand points about twice as
    long (docs/speed.md has both, and the fits).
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
    N = default_near(C, F) if near is None else min(int(near), C)
    if N < C and (N < MIN_NEAR or C % 2 or F < 2):
        raise CarveError(f"build_field: a near grid must have >= {MIN_NEAR} cells a side, in an even crop at "
                         f"a level >= 2; got near={near}, crop={C}, level={F}")
    kw = dict(F=F, C=C, N=N, max_dist=float(max_dist), max_inside=float(max_inside))
    if center is not None:
        # Checked in NumPy where it is concrete (eager jnp operations are a dispatch each).
        center = jnp.asarray(center, jnp.float32) if is_traced(center) else np.asarray(center, np.float32)
        if center.shape != (3,) or not (is_traced(center) or bool(np.all(np.isfinite(center)))):
            raise CarveError(f"build_field: center must be a finite (3,) point in mm, got {center}")
    if is_traced(vm.origin):
        return _field_any(vm, center, **kw)
    field = Field(*_field_stored(vm, center, **kw), cell=float(cell), max_dist=float(max_dist),
                  max_inside=float(max_inside), far_cell=_far_cell(cell, N, C))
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


def _trilinear(sdf, q):
    """Trilinear value of a ``(C, C, C)`` grid at cell-centre coordinates ``q`` (..., 3)
    (clamped to the grid) and its gradient in cells (0 across the border outside)."""
    C = sdf.shape[-1]
    qc = jnp.clip(q, 0.0, C - 1.0)
    i0 = jnp.clip(jnp.floor(qc).astype(jnp.int32), 0, C - 2)
    f = qc - i0.astype(jnp.float32)
    # One gather of each point's 2x2x2 block: XLA's CPU backend ran 8 one-value gathers as
    # 8 passes, each missing the caches on its own (2x as long; docs/speed.md).
    r = i0.ndim - 1
    dn = jax.lax.GatherDimensionNumbers(offset_dims=(r, r + 1, r + 2), collapsed_slice_dims=(),
                                        start_index_map=(0, 1, 2))
    g = jax.lax.gather(sdf, i0, dn, slice_sizes=(2, 2, 2), mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    v = {c: g[..., c[0], c[1], c[2]] for c in _CORNERS}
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
    return val, jnp.where(inside_crop, jnp.stack([gx, gy, gz], -1), 0.0)


def _near_weight(field, q):
    """The near grid's share of a two-grid field's value at near cell-centre coordinates
    ``q``: 1 deeper than :data:`BLEND` cells inside its outermost centres, falling linearly
    to 0 at them (0 beyond), and its gradient (mm^-1)."""
    lo, hi = q, field.near - 1.0 - q  # (..., 3) cells in from the outermost centres, each side
    m_ax = jnp.minimum(lo, hi)
    m = jnp.min(m_ax, axis=-1)
    ramp = (m > 0.0) & (m < BLEND)
    # d m / d q: +-1 along the axis (and side) that is nearest (ties have measure zero)
    dm = jnp.where(m_ax == m[..., None], jnp.where(lo <= hi, 1.0, -1.0), 0.0)
    return jnp.clip(m / BLEND, 0.0, 1.0), jnp.where(ramp[..., None], dm / (BLEND * field.cell), 0.0)


def field_value_and_grad(field: Field, pts):
    """The signed distance (mm) at points ``(..., 3)`` (trilinear in the cell-centre values,
    negative inside; not clamped at 0 as :func:`field_distance` is) and its analytic
    gradient (mm/mm) ``(..., 3)``, in one pass of 8 look-ups a point (16 for a two-grid
    field: the near value blended into the far one near the near grid's border, see
    :func:`build_field`). Outside the crop the coordinates are clamped to its border cells
    (gradient 0 across). Not jitted and not checked (inlined by the caller's ``jit``: the
    ``lm`` residuals' explicit Jacobian uses it); the gradient equals ``jax.grad`` of
    ``field_distance(..., signed=True)``."""
    q = (pts - field.origin) / field.cell - 0.5  # cell-centre coordinates
    val, grad = _trilinear(field.sdf, q)
    grad = grad / field.cell
    if not field.far_cell:
        return val, grad
    w, dw = _near_weight(field, q)
    vf, gf = _trilinear(field.far_sdf, (pts - field.far_origin) / field.far_cell - 0.5)
    gf = gf / field.far_cell
    return vf + w * (val - vf), gf + w[..., None] * (grad - gf) + (val - vf)[..., None] * dw


def _occupied(occ, origin, cell, pts):
    C = occ.shape[-1]
    idx = jnp.floor((pts - origin) / cell).astype(jnp.int32)
    ok = jnp.all((idx >= 0) & (idx < C), axis=-1)
    idx = jnp.clip(idx, 0, C - 1)
    flat = (idx[..., 0] * C + idx[..., 1]) * C + idx[..., 2]
    return ok, ok & occ.reshape(-1).at[flat].get(mode="promise_in_bounds")


def _inside(field, pts):
    in_near, occ = _occupied(field.occ, field.origin, field.cell, pts)
    if not field.far_cell:
        return occ
    return jnp.where(in_near, occ, _occupied(field.far_occ, field.far_origin, field.far_cell, pts)[1])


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
