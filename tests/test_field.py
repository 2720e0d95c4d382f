"""Tests of jaxhand.field: values at cell centres against an exact EDT, trilinear gradients
against finite differences, directions, inside test, jit, batching, truncation."""

from __future__ import annotations

import os
import sys
import warnings

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from scipy import ndimage  # noqa: E402

import importlib  # noqa: E402

# The module, not the function jaxhand.carve that the package re-exports under that name.
C = importlib.import_module("jaxhand.carve")
Fd = importlib.import_module("jaxhand.field")
E = importlib.import_module("jaxhand.edt")
from jaxhand.errors import CarveError  # noqa: E402
from test_carve import SIM, small_masks  # noqa: E402

NAME = SIM[1] if SIM else "spread"


@pytest.fixture(scope="module")
def model7():
    cams, masks, shape = small_masks(NAME)
    return C.carve(masks, cams, level=7), shape


@pytest.fixture(scope="module")
def field7(model7):
    return Fd.build_field(model7[0])


def _crop_offset(vm, f):
    return np.round((np.asarray(f.origin, np.float64) - np.asarray(vm.origin, np.float64)) / f.cell).astype(int)


def test_crop_occupancy_is_the_model(model7, field7):
    vm, f = model7[0], field7
    assert f.crop == 96 and f.cell == pytest.approx(4.0)
    assert not bool(f.truncated) and not bool(f.empty)
    occ = vm.occupancy()
    ijk = np.argwhere(occ) - _crop_offset(vm, f)
    assert np.all((ijk >= 0) & (ijk < f.crop))
    want = np.zeros((f.crop,) * 3, bool)
    want[tuple(ijk.T)] = True
    np.testing.assert_array_equal(np.asarray(f.occ), want)


def test_values_at_cell_centres_match_exact_edt(field7):
    f = field7
    occ = np.asarray(f.occ)
    sdf = np.asarray(f.sdf)
    d_out = ndimage.distance_transform_edt(~occ) * f.cell - f.cell / 2  # centre to nearest occupied centre
    d_in = ndimage.distance_transform_edt(occ) * f.cell - f.cell / 2
    out = ~occ
    near = out & (d_out <= f.max_dist)
    np.testing.assert_allclose(sdf[near], d_out[near], atol=1e-3)
    np.testing.assert_allclose(sdf[out & ~near], f.max_dist)  # clamped beyond
    inner = occ & (d_in <= f.max_inside)
    np.testing.assert_allclose(sdf[inner], -d_in[inner], atol=1e-3)
    assert np.all(sdf[occ] < 0) and np.all(sdf[out] > 0)
    # sampling exactly at the centres returns the grid values
    centres = np.asarray(f.centers()).reshape(-1, 3)
    pick = np.random.default_rng(0).choice(len(centres), 4000, replace=False)
    got = np.asarray(Fd.field_distance(f, centres[pick], signed=True))
    np.testing.assert_allclose(got, sdf.reshape(-1)[pick], atol=1e-3)


def test_squared_transform_matches_scipy_for_every_window():
    """The squared transform (the first pass a 1-D distance by doubling, the others min-plus
    windows) against scipy's exact transform: equal wherever the nearest site is within the
    window on every axis (in particular wherever the distance is at most ``W``), and never
    below the exact value; windows on both sides of the doubling's powers of two (a window
    of one cell, the inside's default, is the box transform)."""
    rng = np.random.default_rng(5)
    sites = np.zeros((30, 26, 34), bool)
    for _ in range(8):
        sites[tuple(rng.integers(0, n) for n in sites.shape)] = True
    d2, idx = ndimage.distance_transform_edt(~sites, return_indices=True)
    d2 = np.round(d2 ** 2).astype(int)
    reach = np.abs(idx - np.indices(sites.shape)).max(0)  # the nearest site's largest axis offset
    pred = jnp.bool_(True)
    for W in (1, 2, 3, 4, 7, 8, 9, 16, 17, 51):  # 51: the first pass in int16 instead of uint8
        got = np.asarray(jax.jit(lambda s, p, W=W: E.sq_edt(s, W, p))(jnp.asarray(sites), pred)).astype(int)
        inw = reach <= W
        np.testing.assert_array_equal(got[inw], d2[inw])
        assert np.all(got >= np.minimum(d2, E.BIG))
        assert np.all(got[d2 > 3 * W * W] >= W * W + 1)  # far cells read as beyond the window
        assert inw.sum() > 100 and ((~inw).sum() > 100 or W > max(sites.shape))  # both sides are exercised


def test_default_inside_clamp_changes_no_reading_of_the_fitters(model7, field7):
    """The default ``max_inside`` (1.5 cells) against a deep one (12 mm): the grids agree
    down to 1.5 cells inside; at points on every side of the surface the positive part of
    the distance, its gradient where positive, the direction and the inside test are the
    same (what the ``lm`` rows, the penalty and the paper's step read)."""
    vm, f = model7[0], field7
    deep = Fd.build_field(vm, max_inside=12.0)
    assert f.max_inside == pytest.approx(1.5 * f.cell) and deep.max_inside == 12.0
    a, b = np.asarray(f.sdf), np.asarray(deep.sdf)
    shallow = b >= -1.5 * f.cell
    assert (~shallow).sum() > 100  # the model has cells deeper than the clamp
    np.testing.assert_array_equal(a[shallow], b[shallow])
    np.testing.assert_array_equal(a[~shallow], -1.5 * f.cell)
    # points in and around the model: within 3 cells of an occupied cell, off the centres
    rng = np.random.default_rng(11)
    occ = np.asarray(f.occ)
    ijk = np.argwhere(ndimage.binary_dilation(occ, iterations=3))
    ijk = ijk[rng.choice(len(ijk), 4000, replace=False)]
    pts = jnp.asarray(np.asarray(f.origin) + (ijk + rng.random((4000, 3))) * f.cell, jnp.float32)
    va, ga = Fd.field_value_and_grad(f, pts)
    vb, gb = Fd.field_value_and_grad(deep, pts)
    va, ga, vb, gb = map(np.asarray, (va, ga, vb, gb))
    pos = vb > 0
    assert 500 < pos.sum() < 3500  # both sides of the surface are sampled
    np.testing.assert_array_equal(va[pos], vb[pos])
    np.testing.assert_array_equal(ga[pos], gb[pos])
    assert np.all(va[~pos] <= 0)
    np.testing.assert_array_equal(np.asarray(Fd.field_distance(f, pts)), np.asarray(Fd.field_distance(deep, pts)))
    np.testing.assert_array_equal(np.asarray(Fd.field_direction(f, pts)), np.asarray(Fd.field_direction(deep, pts)))
    np.testing.assert_array_equal(np.asarray(Fd.field_inside(f, pts)), np.asarray(Fd.field_inside(deep, pts)))


def test_distance_is_correct_60mm_out(model7, field7):
    """Against the brute-force distance to the model's voxel centres (no crop involved)."""
    vm, f = model7[0], field7
    vc = vm.centers().astype(np.float64)
    rng = np.random.default_rng(1)
    lo, hi = vm.bounds()
    pts = (lo - 70.0) + rng.random((600, 3)) * (hi - lo + 140.0)
    q = (pts - np.asarray(f.origin)) / f.cell
    pts = np.asarray(f.origin) + (np.floor(q) + 0.5) * f.cell  # cell centres (exact there)
    d = np.sqrt(((pts[:, None, :] - vc[None]) ** 2).sum(-1)).min(1) - f.cell / 2
    got = np.asarray(Fd.field_distance(f, pts))
    inside = d <= 0
    ok = (~inside) & (d <= 60.0)
    assert ok.sum() > 100
    np.testing.assert_allclose(got[ok], d[ok], atol=1e-3)
    assert np.all(got[inside] == 0)
    far = d > f.max_dist + 1e-3
    np.testing.assert_allclose(got[far], f.max_dist)


def test_gradient_matches_finite_differences(field7):
    f = field7
    rng = np.random.default_rng(2)
    occ = np.asarray(f.occ)
    # points within ~30 mm of the model, kept away from cell-centre planes (kinks of trilinear)
    ijk = np.argwhere(ndimage.binary_dilation(occ, iterations=6) & ~occ)
    ijk = ijk[rng.choice(len(ijk), 300, replace=False)]
    frac = 0.2 + 0.6 * rng.random((300, 3))
    pts = jnp.asarray(np.asarray(f.origin) + (ijk + 0.5 + frac) * f.cell, jnp.float32)
    g = jax.vmap(jax.grad(lambda p: Fd.field_distance(f, p)))(pts)
    eps = 0.05
    fd = np.stack([(np.asarray(Fd.field_distance(f, pts + eps * e)) - np.asarray(Fd.field_distance(f, pts - eps * e)))
                   / (2 * eps) for e in np.eye(3, dtype=np.float32)], -1)
    np.testing.assert_allclose(np.asarray(g), fd, atol=2e-3)
    # the analytic gradient used for directions is that of the signed distance
    _, grad = Fd.field_value_and_grad(f, pts)
    gs = jax.vmap(jax.grad(lambda p: Fd.field_distance(f, p, signed=True)))(pts)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(gs), atol=1e-4)
    # jacfwd agrees with grad
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.jacfwd(lambda p: Fd.field_distance(f, p)))(pts)),
                               np.asarray(g), atol=1e-5)


def test_direction_and_inside(model7, field7):
    vm, f = model7
    f = field7
    occ_model = vm.occupancy()
    centres = vm.centers()
    assert np.all(np.asarray(Fd.field_inside(f, centres)))
    assert np.all(np.asarray(Fd.field_distance(f, centres)) == 0)
    np.testing.assert_array_equal(np.asarray(Fd.field_direction(f, centres)), 0.0)
    # points 5-40 mm outside: unit directions that lead toward the model
    rng = np.random.default_rng(3)
    lo, hi = vm.bounds()
    pts = lo - 40 + rng.random((3000, 3)) * (hi - lo + 80)
    d = np.asarray(Fd.field_distance(f, pts))
    pts = pts[(d > 5) & (d < 40)][:500]
    d = np.asarray(Fd.field_distance(f, pts))
    u = np.asarray(Fd.field_direction(f, pts))
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-5)
    assert not np.any(np.asarray(Fd.field_inside(f, pts)))
    step = np.asarray(Fd.field_distance(f, pts + 2.0 * u))
    assert np.mean(step < d - 1.0) > 0.95
    # one-pass sampler agrees
    ds, us, ins = Fd.field_sample(f, pts)
    np.testing.assert_allclose(np.asarray(ds), d)
    np.testing.assert_allclose(np.asarray(us), u)
    # far away: clamped distance, direction toward the centroid
    far = np.asarray(f.centroid) + np.array([[400.0, 0, 0], [0, -500.0, 0]])
    np.testing.assert_allclose(np.asarray(Fd.field_distance(f, far)), f.max_dist)
    uf = np.asarray(Fd.field_direction(f, far))
    np.testing.assert_allclose(uf, [[-1, 0, 0], [0, 1, 0]], atol=1e-5)
    del occ_model


def test_surface_points_inside_and_near(model7, field7):
    _, shape = model7
    pts = shape.surface_points(3000)
    assert np.all(np.asarray(Fd.field_inside(field7, pts)))
    assert np.all(np.asarray(Fd.field_distance(field7, pts)) < 0.5 * field7.cell + 1e-4)


def test_build_inside_jit_and_sampling_in_jit(model7, field7):
    vm = model7[0]

    @jax.jit
    def f(vm, pts):
        fld = Fd.build_field(vm)
        d, u, ins = Fd.field_sample(fld, pts)
        return d, fld.sdf

    pts = jnp.asarray(vm.centers()[:50] + 10.0)
    d, sdf = f(vm, pts)
    np.testing.assert_allclose(np.asarray(sdf), np.asarray(field7.sdf))
    np.testing.assert_allclose(np.asarray(d), np.asarray(Fd.field_distance(field7, pts)))
    # the eager path traces (and compiles) once per configuration
    from jaxhand.tracing import trace_count
    Fd.build_field(vm)
    n = trace_count("_field_arrays")
    again = Fd.build_field(vm)
    assert trace_count("_field_arrays") == n
    np.testing.assert_array_equal(np.asarray(again.sdf), np.asarray(field7.sdf))
    assert (again.cell, again.max_dist, again.max_inside) == (field7.cell, field7.max_dist, field7.max_inside)


def test_batched_and_level8_and_truncated():
    cams, m1, _ = small_masks(SIM[0] if SIM else "open")
    m2 = small_masks(NAME)[1]
    vb = C.carve_batch(np.stack([m1, m2]), cams, level=6)
    fb = Fd.build_field(vb)
    assert fb.sdf.shape == (2, 48, 48, 48)
    for b in range(2):
        one = Fd.build_field(vb.frame(b))
        np.testing.assert_allclose(np.asarray(fb.sdf[b]), np.asarray(one.sdf))
    with pytest.raises(CarveError, match="several frames"):
        Fd.field_distance(fb, np.zeros((1, 3)))
    fb2 = Fd.build_field(vb, near=32)  # two grids, batched: each frame's own
    assert fb2.sdf.shape == (2, 32, 32, 32) and fb2.far_sdf.shape == (2, 24, 24, 24)
    for b in range(2):
        one = Fd.build_field(vb.frame(b), near=32)
        for k in ("sdf", "far_sdf", "origin", "far_origin", "centroid"):
            np.testing.assert_allclose(np.asarray(getattr(fb2, k)[b]), np.asarray(getattr(one, k)))
    # a level 8 model gives a 2 mm field by default; reduced to 4 mm, a cell is occupied
    # when any of its voxels is
    vm8 = C.carve(m1, cams, level=8)
    f8 = Fd.build_field(vm8)
    assert f8.cell == pytest.approx(2.0) and f8.crop == 192 and f8.near == 128
    np.testing.assert_array_equal(np.asarray(f8.occ).sum(), vm8.occupancy().sum())
    f8 = Fd.build_field(vm8, level=7)
    assert f8.cell == pytest.approx(4.0)
    occ8 = vm8.occupancy().reshape(128, 2, 128, 2, 128, 2).any((1, 3, 5))
    ijk = np.argwhere(occ8) - _crop_offset(vm8, f8)
    want = np.zeros((f8.crop,) * 3, bool)
    want[tuple(ijk.T)] = True
    np.testing.assert_array_equal(np.asarray(f8.occ), want)
    # a crop too small for the model and its margin is flagged
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        small = Fd.build_field(vb.frame(0), crop=16)
    assert bool(small.truncated) and any("crop" in str(x.message) for x in w)
    with pytest.raises(CarveError, match="level"):
        Fd.build_field(vb.frame(0), level=7)


@pytest.fixture(scope="module")
def fields8():
    """A level 8 model (a spread hand, 200 mm long: its ends 28 mm inside the near grid) and
    its default two-grid field beside the one-grid field (``near=192``) of the same crop
    and centre."""
    cams, masks, _ = small_masks(NAME)
    vm = C.carve(masks, cams, level=8)
    lo, hi = vm.bounds()
    c = ((lo + hi) / 2).astype(np.float32)
    return vm, c, Fd.build_field(vm, center=c), Fd.build_field(vm, center=c, near=192)


def _near_depth(f, pts):
    """Cells from a two-grid field's near border (its outermost centres) in to ``pts``."""
    q = (np.asarray(pts, np.float64) - np.asarray(f.origin)) / f.cell - 0.5
    return np.minimum(q, f.near - 1 - q).min(-1)


def test_level8_field_is_a_near_grid_and_the_crop_at_4mm(fields8):
    """Level 8's default field: a 128-cell near grid holding the exact EDT of its occupancy
    (scipy), and the whole 192-cell crop at 4 mm (the level 7 field about the same centre,
    its outside values 1 mm larger).
    Sampled anywhere in the crop it equals the one-grid field deeper than ``BLEND`` cells in
    the near grid, is within one far cell of it elsewhere (where neither is clamped), and has
    the same inside test in the near grid (a superset beyond: 4 mm cells)."""
    vm, c, two, one = fields8
    assert (two.crop, two.near, two.cell, two.far_cell) == (192, 128, 2.0, 4.0)
    assert (one.crop, one.near, one.far_cell) == (192, 192, 0.0)
    assert not bool(two.truncated) and not bool(one.truncated)
    occ, sdf = np.asarray(two.occ), np.asarray(two.sdf)
    assert occ.sum() == vm.occupancy().sum()  # the model lies in the near grid
    d_out = ndimage.distance_transform_edt(~occ) * two.cell - two.cell / 2
    within = ~occ & (d_out <= two.max_dist)
    np.testing.assert_allclose(sdf[within], d_out[within], atol=1e-3)
    # the far grid: the level 7 field about the same centre, its outside values measured
    # to half a near cell (1 mm) short of the nearest occupied centre instead of 2 mm
    f7 = Fd.build_field(vm, level=7, center=c, max_inside=two.max_inside)
    s7, o7 = np.asarray(f7.sdf), np.asarray(f7.occ)
    np.testing.assert_array_equal(np.asarray(two.far_occ), o7)
    np.testing.assert_allclose(np.asarray(two.far_sdf), np.where(o7, s7, np.minimum(s7 + 1.0, two.max_dist)),
                               atol=1e-4)
    np.testing.assert_allclose(np.asarray(two.far_origin), np.asarray(f7.origin))
    # a deeper inside clamp reaches the far grid too (its inside transform's window is its own)
    deep, deep7 = Fd.build_field(vm, center=c, max_inside=12.0), Fd.build_field(vm, level=7, center=c, max_inside=12.0)
    o7 = np.asarray(deep7.occ)
    np.testing.assert_allclose(np.asarray(deep.far_sdf)[o7], np.asarray(deep7.sdf)[o7], atol=1e-4)
    assert np.asarray(deep7.sdf)[o7].min() < -8.0  # the model has far cells deeper than the default clamp
    rng = np.random.default_rng(8)
    pts = (np.asarray(one.origin) + rng.random((60000, 3)) * one.crop * one.cell).astype(np.float32)
    v1 = np.asarray(Fd.field_distance(one, pts, signed=True))
    v2 = np.asarray(Fd.field_distance(two, pts, signed=True))
    m = _near_depth(two, pts)
    deep = m >= Fd.BLEND
    np.testing.assert_allclose(v2[deep], v1[deep], atol=1e-4)
    rest = ~deep & (v1 < one.max_dist - two.far_cell)
    assert rest.sum() > 200 and (rest & (m > 0)).sum() > 50  # the blend and the far grid are sampled
    assert np.all(np.abs(v2[rest] - v1[rest]) <= two.far_cell)
    i1, i2 = np.asarray(Fd.field_inside(one, pts)), np.asarray(Fd.field_inside(two, pts))
    in_near = m > -0.5
    np.testing.assert_array_equal(i2[in_near], i1[in_near])
    assert np.all(i2[~in_near] >= i1[~in_near])


def test_level8_field_is_continuous_and_its_gradient_exact(fields8):
    """Across the blend and the near grid's border the two-grid field has no step (along
    lines at 0.05 mm, every change is within the slope of a distance plus the blend's), and
    its analytic gradient is autodiff's and the finite differences' there."""
    vm, c, two, one = fields8
    lo, hi = vm.bounds()
    ts = np.arange(0.0, 120.0, 0.05, dtype=np.float32)
    for axis, sign, end in [(2, 1, hi), (2, -1, lo), (0, 1, hi)]:
        start = c.copy()
        start[axis] = end[axis]
        line = np.repeat(start[None], len(ts), 0)
        line[:, axis] += sign * ts
        v = np.asarray(Fd.field_distance(two, line, signed=True))
        m = _near_depth(two, line)
        crosses = (m[:-1] > 0) & (m[:-1] < Fd.BLEND) & (v[:-1] < two.max_dist - 1)
        assert crosses.sum() > 20  # the line runs through the blend unclamped
        assert np.all(np.abs(np.diff(v)) <= 1.5 * 0.05 + 1e-4)
    rng = np.random.default_rng(9)
    pts = (np.asarray(one.origin) + rng.random((40000, 3)) * one.crop * one.cell).astype(np.float32)
    m = _near_depth(two, pts)
    fn = lambda f, org: np.abs(((pts - np.asarray(org)) / f - 0.5) % 1.0 - 0.5)  # noqa: E731
    off_planes = np.all((fn(two.cell, two.origin) < 0.45) & (fn(two.far_cell, two.far_origin) < 0.45), -1)
    off_planes &= np.abs(m - np.round(m)) > 0.05  # off the blend's kinks
    v1 = np.asarray(Fd.field_distance(one, pts))
    sel = np.where(off_planes & (m < Fd.BLEND) & (v1 > 1.0) & (v1 < one.max_dist - 10))[0][:300]
    assert len(sel) > 100
    p = jnp.asarray(pts[sel])
    _, grad = Fd.field_value_and_grad(two, p)
    ga = jax.vmap(jax.grad(lambda x: Fd.field_distance(two, x, signed=True)))(p)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(ga), atol=1e-4)
    eps = 0.02
    fd = np.stack([(np.asarray(Fd.field_distance(two, p + eps * e)) - np.asarray(Fd.field_distance(two, p - eps * e)))
                   / (2 * eps) for e in np.eye(3, dtype=np.float32)], -1)
    np.testing.assert_allclose(np.asarray(grad), fd, atol=5e-3)
    assert Fd.build_field(vm, near=500, level=6).far_cell == 0.0  # a near grid as large as the crop: one grid
    for bad in (dict(near=9), dict(near=127, crop=191)):
        with pytest.raises(CarveError, match="near"):
            Fd.build_field(vm, **bad)


def test_empty_model_field():
    cams, masks, _ = small_masks(NAME)
    vm = C.carve(np.zeros_like(masks), cams, level=6, allow_empty=True)
    f = Fd.build_field(vm)
    assert bool(f.empty)
    np.testing.assert_allclose(np.asarray(f.sdf), f.max_dist)
    assert not np.any(np.asarray(Fd.field_inside(f, np.zeros((3, 3)))))


def test_the_fields_cpu_options_change_no_value():
    """The field build compiles with the voxel stages' CPU options
    (``jaxhand.cpu_options.VOXEL_OPTIONS``: classic emitters, min/max without NaN
    propagation); built by a program compiled with XLA's default options instead, every
    array of the field is the same bit for bit: one grid and two, the default inside clamp
    and a deeper one."""
    from jaxhand.cpu_options import VOXEL_OPTIONS, jit_kwargs
    from jaxhand.program_cache import cached_jit

    assert jit_kwargs(VOXEL_OPTIONS) == {"compiler_options": VOXEL_OPTIONS}
    cams, m, _ = small_masks(NAME)
    vm = C.carve(m, cams, level=6)
    plain = cached_jit(Fd._field_arrays, static_argnames=Fd._STATIC)
    for kw in ({}, {"near": 32}, {"max_inside": 12.0}):
        a = Fd.build_field(vm, **kw)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(Fd, "_field_stored", plain)
            b = Fd.build_field(vm, **kw)
        assert float(np.asarray(a.sdf).min()) < 0.0 < float(np.asarray(a.sdf).max())  # inside and outside
        for k in Fd._ARRAYS:
            assert np.array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k))), (kw, k)
