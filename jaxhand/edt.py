"""The windowed exact squared Euclidean distance transform on a 3-D grid (jittable).

The separable squared EDT (Saito-Toriwaki / Felzenszwalb): the first pass the 1-D distance
on each line by doubling, the others min-plus windows, each pass limited to a window of
``W`` cells (exact within it, beyond it never below the truth). Its cost follows the grid,
not the workspace. :mod:`jaxhand.field` builds its distance fields with :func:`sq_edt`;
docs/carving.md has the argument and docs/speed.md the figures.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .cpu_options import materialise

__all__ = ["BIG", "sq_edt"]

BIG = 30000  # "no site within the window" in the int16 squared distances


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
    ``g`` padded by ``W`` cells of ``BIG`` along that axis (:func:`_padded`: sites outside
    the array count as absent); ``out`` has ``g``'s shape."""
    n = gp.shape[axis] - 2 * W
    out = jax.lax.slice_in_dim(gp, W, W + n, axis=axis)
    for d in range(1, W + 1):
        dd = jnp.int16(d * d)
        out = jnp.minimum(out, jax.lax.slice_in_dim(gp, W + d, W + d + n, axis=axis) + dd)
        out = jnp.minimum(out, jax.lax.slice_in_dim(gp, W - d, W - d + n, axis=axis) + dd)
    return jnp.minimum(out, BIG)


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
        d = materialise(pred, step, d)
        s *= 2
    return d


def _box_edt(sites, pred):
    """:func:`sq_edt` with a one-cell window, the general passes' values exactly (``BIG``
    where the 3 x 3 x 3 box holds no site): an offset of at most one cell is its own square,
    so each pass adds 1, in ``uint8`` until the last (half the traffic, one pass fewer)."""
    far = jnp.uint8(4)
    d = jnp.where(sites, jnp.uint8(0), far)
    box = lambda d, axis: jnp.minimum(d, jnp.minimum(_shifted(d, 1, axis, far), _shifted(d, -1, axis, far))
                                      + jnp.uint8(1))
    for axis in (0, 1):
        d = materialise(pred, lambda d, axis=axis: box(d, axis), d)
    d = box(d, 2)
    return jnp.where(d < 4, d.astype(jnp.int16), jnp.int16(BIG))


def sq_edt(sites, W, pred):
    """Squared distance (cells^2, int16) from each cell centre to the nearest site, exact
    up to ``W`` cells (beyond: >= W**2 + 1 or ``BIG``). The first pass (binary sites, axis
    0) is the 1-D distance on each line (:func:`_line_distance`), squared; the others are
    min-plus passes. A one-cell window (the inside's default) is :func:`_box_edt`."""
    if W == 1:
        return _box_edt(sites, pred)
    d = _line_distance(sites, 0, W, pred)
    g = materialise(pred, lambda d: _padded(jnp.where(d <= W, d.astype(jnp.int16) ** 2, jnp.int16(BIG)), 1, W,
                                            BIG), d)
    g = materialise(pred, lambda g: _padded(_minplus(g, 1, W), 2, W, BIG), g)
    return materialise(pred, lambda g: _minplus(g, 2, W), g)
