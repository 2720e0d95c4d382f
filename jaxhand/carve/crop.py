"""A voxel model's occupancy on a cubic crop at a chosen level (jittable).

:mod:`jaxhand.field` builds its grids from these: the occupied octants of each level
(:func:`occupied_lists`), their bounds at a level (:func:`occupied_bounds`) and the
occupancy of a crop of ``C`` cells a side at level ``F`` (:func:`crop_occupancy`: a cell is
occupied when any model voxel in it is).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..cpu_options import materialise
from .voxels import BLACK, CHILD_BITS as _CHILD_BITS, GRAY, VoxelModel, unpack_codes as _unpack

__all__ = ["occupied_lists", "occupied_bounds", "crop_occupancy"]


def occupied_lists(vm: VoxelModel):
    """Per level ``l`` (1..L): ``(coords (8 * cap, 3) int32, occupied (8 * cap,) bool)``."""
    out = []
    for lv in range(1, vm.level + 1):
        par = _unpack(vm.parents[lv - 1])  # (cap, 3)
        col = vm.colours[lv - 1]  # (8, cap)
        xyz = (2 * par[None, :, :] + jnp.asarray(_CHILD_BITS)[:, None, :]).reshape(-1, 3)
        occ = (col == BLACK) | ((col == GRAY) if lv == vm.level else False)
        out.append((xyz, occ.reshape(-1)))
    return out


def occupied_bounds(lists, F):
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


def crop_occupancy(lists, o_F, F, C, pred):
    """Occupancy ``(C, C, C)`` at level F of the crop starting at cell ``o_F`` (3,), built
    coarse to fine: the grid of level l covers the crop, is upsampled x2 into level l + 1
    and receives that level's BLACK octants; octants finer than F land in their cell."""
    size_at = lambda lv: ((C - 1) >> (F - lv)) + 2
    # Per-level crop origins, computed once into a buffer: left in the fusions, XLA would
    # re-derive these scalars for every cell of the grids.
    offs = materialise(pred, lambda o: jnp.stack([o >> (F - lv) for lv in range(F + 1)]), o_F)  # (F + 1, 3)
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
