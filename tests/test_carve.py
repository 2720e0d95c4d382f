"""Tests of jaxhand.carve: the octree equals the dense reference, is conservative, reports
bad input, and compiles once per static shape.

Masks come from analytic hand-like shapes (unions of capsules and ellipsoids, rasterised
exactly per pixel by a ray test) through the rig cameras; ``scene(name)`` is the one place
to change to use the hand simulator instead, and the ``sim`` tests use it when present.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))  # test_field.py imports the scene helpers


import importlib  # noqa: E402

# The module, not the function jaxhand.carve that the package re-exports under that name.
C = importlib.import_module("jaxhand.carve")
from jaxhand.camera import make_camera, rig  # noqa: E402
from jaxhand.errors import CarveError, SilhouetteError  # noqa: E402


# --------------------------------------------------------------------------- analytic scenes


class Shape:
    """A union of capsules ``(a (3,), b (3,), r)`` and ellipsoids ``(c (3,), A (3, 3))``
    (points ``c + A @ s`` for unit ``s``), in world mm."""

    def __init__(self, capsules=(), ellipsoids=()):
        self.capsules = [(np.asarray(a, float), np.asarray(b, float), float(r)) for a, b, r in capsules]
        self.ellipsoids = [(np.asarray(c, float), np.asarray(A, float)) for c, A in ellipsoids]

    def transformed(self, R, t):
        R, t = np.asarray(R, float), np.asarray(t, float)
        return Shape([(R @ a + t, R @ b + t, r) for a, b, r in self.capsules],
                     [(R @ c + t, R @ A) for c, A in self.ellipsoids])

    def hits(self, o, d):
        """Rays from ``o (3,)`` along unit ``d (M, 3)``: bool (M,) whether each meets the shape."""
        hit = np.zeros(len(d), bool)
        for a, b, r in self.capsules:
            e, w = b - a, a - o
            ed, wd = d @ e, d @ w
            A = e @ e - ed ** 2
            B = w @ e - wd * ed
            Cc = w @ w - wd ** 2
            s = np.clip(-B / np.maximum(A, 1e-12), 0.0, 1.0)
            hit |= A * s * s + 2 * B * s + Cc <= r * r
        for c, M in self.ellipsoids:
            Mi = np.linalg.inv(M)
            o2, d2 = Mi @ (o - c), d @ Mi.T
            dd = np.einsum("ij,ij->i", d2, d2)
            od = d2 @ o2
            hit |= o2 @ o2 - od ** 2 / dd <= 1.0
        return hit

    def surface_points(self, n=4000, seed=0):
        """About ``n`` points on the surfaces of all primitives (inside the union)."""
        rng = np.random.default_rng(seed)
        prims = len(self.capsules) + len(self.ellipsoids)
        k = max(n // prims, 16)
        pts = []
        for a, b, r in self.capsules:
            s = rng.normal(size=(k, 3))
            s /= np.linalg.norm(s, axis=1, keepdims=True)
            pts.append(a + rng.random((k, 1)) * (b - a) + r * s)  # a point on the swept sphere
        for c, M in self.ellipsoids:
            s = rng.normal(size=(k, 3))
            s /= np.linalg.norm(s, axis=1, keepdims=True)
            pts.append(c + s @ M.T)
        return np.concatenate(pts)

    def render(self, cams):
        """Exact masks ``(N, H, W)`` uint8 {0, 255}: a pixel is hand iff the ray through its
        centre meets the shape (distortion undone with OpenCV)."""
        import cv2

        out = []
        for cam in cams:
            K, dist, R, t = (np.asarray(a, np.float64) for a in (cam.K, cam.dist, cam.R, cam.t))
            vv, uu = np.mgrid[0:cam.height, 0:cam.width]
            uv = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64)[:, None, :]
            xy = cv2.undistortPoints(uv, K, dist).reshape(-1, 2)
            d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ R  # camera -> world directions
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = -R.T @ t
            out.append(np.where(self.hits(o, d), 255, 0).astype(np.uint8).reshape(cam.height, cam.width))
        return np.stack(out)


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    th = np.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def hand_like(curl=0.0, spread=0.0):
    """A right-hand-sized shape (mm): palm ellipsoid at the origin (palm toward -Y, fingers
    toward +Z), four two-segment fingers and a thumb; ``curl`` (0..1) bends the fingers
    toward the palm, ``spread`` (deg) fans them."""
    caps = []
    xs = [-27.0, -9.0, 9.0, 27.0]
    lengths = [62.0, 72.0, 68.0, 54.0]
    radii = [8.0, 8.5, 8.0, 7.0]
    for i, (x, L, r) in enumerate(zip(xs, lengths, radii)):
        fan = np.radians(spread * (i - 1.5) / 1.5)
        base = np.array([x, 0.0, 45.0])
        d1 = np.array([np.sin(fan), 0.0, np.cos(fan)])
        k = base + 0.55 * L * d1
        bend = np.radians(100.0 * curl)
        d2 = np.array([np.sin(fan) * np.cos(bend), -np.sin(bend), np.cos(fan) * np.cos(bend)])
        caps += [(base, k, r), (k, k + 0.5 * L * d2, r * 0.9)]
    tb = np.array([34.0, -6.0, -15.0])
    tk = tb + np.array([28.0, -14.0, 22.0])
    caps += [(tb, tk, 10.0), (tk, tk + np.array([10.0, -8.0 - 10 * curl, 24.0]), 8.5)]
    ell = [((0.0, 0.0, 5.0), np.diag([44.0, 15.0, 48.0])), ((0.0, 0.0, -48.0), np.diag([28.0, 20.0, 18.0]))]
    return Shape(caps, ell)


SCENES = {
    "open": lambda: hand_like(),
    "curled": lambda: hand_like(curl=0.8).transformed(_rot([1, 0.3, 0], 35), [10.0, -5.0, 8.0]),
    "spread": lambda: hand_like(spread=18.0).transformed(_rot([0.2, 0.1, 1], 60), [-12.0, 6.0, -10.0]),
    "blobs": lambda: Shape([((-40, 0, 0), (40, 10, 20), 18.0)], [((0, 0, -30), _rot([1, 1, 0], 30) @ np.diag([50, 25, 30]))]),
}


def scene(name):
    """The shape of a named scene (use ``shape.render(cams)`` and ``shape.surface_points()``).
    To move these tests onto the hand simulator, return an object with the same two methods."""
    return SCENES[name]()


_MASK_CACHE: dict = {}


def masks_for(name, rig_name="4view", **rig_kw):
    key = (name, rig_name, tuple(sorted(rig_kw.items())))
    if key not in _MASK_CACHE:
        cams = rig(rig_name, **rig_kw)
        _MASK_CACHE[key] = (cams, scene(name).render(cams))
    return _MASK_CACHE[key]


# --------------------------------------------------------------------------- hand-simulator scenes

try:  # the simulator is the preferred source of masks; analytic shapes stand in without it
    from jaxhand import sim as _sim
    from jaxhand.hand import default_hand as _default_hand
    from jaxhand.hand import skin as _skin
except ImportError:  # pragma: no cover
    _sim = None

W_, H_, F_ = 320, 240, 400.0  # small images keep the tests fast; carving cost does not depend on it


def small_rig(name):
    return rig(name, width=W_, height=H_, focal=F_)


class SimHand:
    """A posed simulator hand with the Shape interface (render, surface_points)."""

    def __init__(self, pose):
        self.model = _default_hand()
        self.pose = _sim.named_pose(pose) if isinstance(pose, str) else np.asarray(pose, np.float32)

    def render(self, cams):
        return _sim.render_silhouettes(self.model, self.pose, cams)

    def surface_points(self, n=6000, seed=0):
        v = np.asarray(_skin(self.model, self.pose), np.float64)
        f = np.asarray(self.model.faces)
        rng = np.random.default_rng(seed)
        k = rng.integers(0, len(f), n)
        w = rng.dirichlet(np.ones(3), n)
        return np.concatenate([v, np.einsum("nk,nkd->nd", w, v[f[k]])])


def sim_scenes():
    if _sim is None:
        return []
    rnd = _sim.random_poses(2, seed=3, spread=1.0, wrist_jitter_mm=15.0, wrist_jitter_deg=25.0)
    return [("sim-fist", SimHand("fist")), ("sim-spread", SimHand("spread")), ("sim-random", SimHand(rnd[1]))]


_SMALL: dict = {}


def small_masks(name, rig_name="4view"):
    key = (name, rig_name)
    if key not in _SMALL:
        cams = small_rig(rig_name)
        shape = dict(sim_scenes()).get(name) or scene(name)
        _SMALL[key] = (cams, shape.render(cams), shape)
    return _SMALL[key]


SIM = ["sim-fist", "sim-spread", "sim-random"] if _sim is not None else []


# --------------------------------------------------------------------------- octree == dense


@pytest.mark.parametrize("level", [5, 6, 7, 8])
def test_octree_equals_dense_4view(level):
    names = (SIM + ["curled"]) if level < 8 else (SIM[:1] or ["open"])
    for name in names:
        cams, masks, _ = small_masks(name)
        vm = C.carve(masks, cams, level=level)
        dense = np.asarray(C.carve_dense(masks, cams, level=level))
        occ = vm.occupancy()
        assert occ.shape == (2 ** level,) * 3
        assert occ.any(), name
        np.testing.assert_array_equal(occ, dense, err_msg=f"{name} level {level}")
        assert vm.n_occupied == occ.sum()


@pytest.mark.parametrize("rig_name,level", [("3view", 6), ("ring8", 5)])
def test_octree_equals_dense_other_rigs(rig_name, level):
    for name in (SIM[1:2] or ["spread"]) + ["blobs"]:
        cams, masks, _ = small_masks(name, rig_name)
        vm = C.carve(masks, cams, level=level)
        np.testing.assert_array_equal(vm.occupancy(), np.asarray(C.carve_dense(masks, cams, level=level)),
                                      err_msg=f"{name} {rig_name} level {level}")


def test_distorted_cameras_equal_dense_and_conservative():
    base = small_rig("4view")
    dists = [(-0.25, 0.08, 0.001, -0.001, 0.0), (0.15, -0.05, 0.0, 0.002, 0.01), (-0.1, 0.0, 0.0, 0.0, 0.0),
             (0.05, 0.02, -0.002, 0.0, 0.0)]
    cams = [make_camera(c.K, c.R, c.t, dist=d, name=c.name, width=c.width, height=c.height)
            for c, d in zip(base, dists)]
    shape = scene("curled")
    masks = shape.render(cams)
    vm = C.carve(masks, cams, level=6)
    occ = vm.occupancy()
    np.testing.assert_array_equal(occ, np.asarray(C.carve_dense(masks, cams, level=6)))
    _assert_points_occupied(vm, occ, shape.surface_points())


# --------------------------------------------------------------------------- conservative


def _assert_points_occupied(vm, occ, pts):
    ijk = np.floor((pts - np.asarray(vm.origin, np.float64)) / vm.voxel_size).astype(int)
    assert np.all((ijk >= 0) & (ijk < occ.shape[0]))
    missed = ~occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    assert not missed.any(), f"{missed.sum()} of {len(pts)} surface points lie in empty voxels, e.g. {pts[missed][:3]}"


@pytest.mark.parametrize("level", [6, 7, 8])
def test_surface_points_lie_in_occupied_voxels(level):
    for name in SIM + ["open", "blobs"]:
        cams, masks, shape = small_masks(name)
        vm = C.carve(masks, cams, level=level)
        _assert_points_occupied(vm, vm.occupancy(), shape.surface_points())


def test_occupied_voxels_hit_every_mask():
    """The other direction of the test: a voxel whose rectangle misses a mask in some view
    is empty, i.e. every occupied voxel's (padded) rectangle holds hand pixels in every
    view. Checked independently in float64 with a 0.01 px tolerance for rounding."""
    for name in (SIM[:2] or ["open"]) + ["curled"]:
        cams, masks, _ = small_masks(name)
        vm = C.carve(masks, cams, level=7)
        ijk = vm.indices()
        h = vm.voxel_size
        lo = np.asarray(vm.origin, np.float64) + ijk * h
        corners = lo[:, None, :] + h * C.CHILD_BITS[None].astype(float)
        sat = C.summed_area_tables(masks)
        for v, cam in enumerate(cams):
            K, R, t = (np.asarray(a, np.float64) for a in (cam.K, cam.R, cam.t))
            xc = corners @ R.T + t
            u = K[0, 0] * xc[..., 0] / xc[..., 2] + K[0, 2]
            w = K[1, 1] * xc[..., 1] / xc[..., 2] + K[1, 2]
            pad = 1.0 + 0.01
            x0 = np.clip(np.floor(u.min(1) - pad + 0.5), 0, cam.width).astype(int)
            x1 = np.clip(np.floor(u.max(1) + pad + 0.5) + 1, 0, cam.width).astype(int)
            y0 = np.clip(np.floor(w.min(1) - pad + 0.5), 0, cam.height).astype(int)
            y1 = np.clip(np.floor(w.max(1) + pad + 0.5) + 1, 0, cam.height).astype(int)
            S = sat[v]
            hits = S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]
            assert np.all(hits > 0), f"{name}: {np.sum(hits == 0)} occupied voxels miss the mask of {cam.name}"
        # and carving with one view's mask emptied in a region removes what only it showed
        cut = masks.copy()
        cut[0, :, : W_ // 2] = 0
        if cut[0].any():
            vm2 = C.carve(cut, cams, level=7)
            assert vm2.n_occupied < vm.n_occupied


# --------------------------------------------------------------------------- errors


def test_empty_mask_is_a_clear_error_or_an_empty_model():
    cams, masks, _ = small_masks(SIM[0] if SIM else "open")
    empty = masks.copy()
    empty[2] = 0
    with pytest.raises(SilhouetteError, match=r"camera 'top'.*empty"):
        C.carve(empty, cams, level=6)
    vm = C.carve(np.zeros_like(masks), cams, level=6, allow_empty=True)
    assert vm.n_occupied == 0 and not vm.occupancy().any()
    assert len(vm.to_trimesh().faces) == 0
    with pytest.raises(CarveError, match="empty"):
        vm.bounds()


def test_full_image_mask_reports_overflow():
    cams = small_rig("4view")
    full = np.full((4, H_, W_), 255, np.uint8)
    with pytest.raises(CarveError, match=r"overflow at level \d+ .*capacity \d+"):
        C.carve(full, cams, level=7)


def test_workspace_that_misses_the_hand_is_reported():
    cams, masks, _ = small_masks(SIM[0] if SIM else "open")
    with pytest.raises(CarveError, match="does not contain the hand"):
        C.carve(masks, cams, level=6, center=(150.0, 0.0, 0.0), size=128.0)
    with pytest.raises(CarveError, match="behind"):
        C.carve(masks, cams, level=6, size=1500.0)
    # A camera looking 60 degrees away from the workspace sees none of it.
    from jaxhand.camera import look_at

    R, t = look_at((0.0, -600.0, 0.0), (600.0 * np.sin(np.radians(60)), -600.0 + 600.0 * np.cos(np.radians(60)), 0.0),
                   (0.0, 0.0, 1.0))
    away = make_camera(cams[0].K, R, t, name="away", width=W_, height=H_)
    m2 = masks.copy()
    m2[0] = 0
    with pytest.raises(CarveError, match="'away' does not see the workspace"):
        C.carve(m2, [away] + list(cams[1:]), level=6, size=128.0, allow_empty=True)
    # Silhouettes that agree on no volume: view 0 shows the hand shifted far to one side.
    bad = masks.copy()
    bad[0] = 0
    bad[0, :40, :40] = 255
    with pytest.raises(CarveError, match="no common volume"):
        C.carve(bad, cams, level=6)


def test_malformed_inputs():
    cams, masks, _ = small_masks(SIM[0] if SIM else "open")
    with pytest.raises(SilhouetteError, match="3 views but 4 cameras"):
        C.carve(masks[:3], cams)
    with pytest.raises(SilhouetteError, match="images are"):
        C.carve(masks[:, :-1], cams)
    f = masks.astype(np.float32)
    f[1, 5, 5] = np.nan
    with pytest.raises(SilhouetteError, match="NaN"):
        C.carve(f, cams)
    with pytest.raises(CarveError, match="level"):
        C.carve(masks, cams, level=0)
    with pytest.raises(CarveError, match="capacity"):
        C.carve(masks, cams, level=6, capacity=(1, 8))
    with pytest.raises(CarveError, match="list of Camera"):
        C.carve(masks, cams[0])
    with pytest.raises(CarveError, match="size"):
        C.carve(masks, cams, size=-1.0)


def test_capacity_forms():
    assert C.default_capacity(7) == (1, 8, 64, 512, 512, 832, 3136)
    assert C.resolve_capacity(64, 6, 512.0) == (1, 8, 64, 512, 512, 64)
    assert C.resolve_capacity((1, 8, 64, 100, 200, 300), 6, 512.0) == (1, 8, 64, 100, 200, 300)
    with pytest.raises(CarveError, match="root"):
        C.resolve_capacity((2, 8, 64, 100, 200, 300), 6, 512.0)


# --------------------------------------------------------------------------- compile once, batch


def test_carving_twice_compiles_once():
    cams, masks, _ = small_masks(SIM[1] if SIM else "spread")
    from jaxhand import program_cache

    def programs():  # the core traced here, or read from the program store (a second suite run)
        return C.trace_count("carve") + program_cache.stats()["loaded"]

    C.carve(masks, cams, level=6)
    n = programs()
    other = small_masks(SIM[0] if SIM else "open")[1]
    a = C.carve(masks, cams, level=6)
    b = C.carve(other, cams, level=6)
    C.carve(masks.astype(bool), cams, level=6)
    assert programs() == n
    assert a.n_occupied != b.n_occupied
    C.carve(masks, cams, level=6, capacity=4099)  # a new static configuration: one program, counted
    assert programs() == n + 1


def test_a_carve_read_at_a_coarser_level_is_that_carve():
    """The octree's levels up to ``l`` of a finer carve are the carve to ``l``
    (``occupancy(l)``, ``n_occupied_at(l)``); ``carve_complete_to`` reads them even where
    a level past ``l`` overflowed, and raises where one before it did."""
    cams, masks, _ = small_masks(SIM[1] if SIM else "spread")
    v5, v6 = C.carve(masks, cams, level=5), C.carve(masks, cams, level=6)
    np.testing.assert_array_equal(v6.occupancy(5), v5.occupancy())
    np.testing.assert_array_equal(v6.occupancy(6), v6.occupancy())
    assert v6.n_occupied_at(5) == v5.n_occupied == int(v6.occupancy(5).sum()) and v6.occupancy(0).all()
    gray5 = int(v6.n_gray[5])
    tight = list(C.resolve_capacity(None, 6, 512.0))
    tight[5] = gray5 // 2  # level 6's octants overflow: level 5 is whole
    with pytest.raises(C.OctreeOverflowError, match="level 5"):
        C.carve(masks, cams, level=6, capacity=tuple(tight))
    vc = C.carve_complete_to(masks, cams, 5, level=6, capacity=tuple(tight))
    np.testing.assert_array_equal(vc.occupancy(5), v5.occupancy())
    with pytest.raises(C.OctreeOverflowError, match="level 5"):
        C.carve_complete_to(masks, cams, 6, level=6, capacity=tuple(tight))
    with pytest.raises(CarveError, match="complete"):
        C.carve_complete_to(masks, cams, 7, level=6)
    with pytest.raises(CarveError, match="level must be"):
        v6.occupancy(7)


def test_batch_equals_frames():
    cams, m1, _ = small_masks(SIM[0] if SIM else "open")
    m2 = small_masks(SIM[1] if SIM else "curled")[1]
    vb = C.carve_batch(np.stack([m1, m2]), cams, level=6)
    assert vb.batch_shape == (2,)
    for b, m in enumerate([m1, m2]):
        np.testing.assert_array_equal(vb.frame(b).occupancy(), C.carve(m, cams, level=6).occupancy())
    with pytest.raises(CarveError, match="frame"):
        vb.occupancy()
    bad = np.stack([m1, np.zeros_like(m1)])
    with pytest.raises(SilhouetteError, match="frame 1"):
        C.carve_batch(bad, cams, level=6)


# --------------------------------------------------------------------------- the model


def test_model_accessors_and_mesh():
    cams, masks, _ = small_masks(SIM[0] if SIM else "open")
    vm = C.carve(masks, cams, level=6, center=(0.0, 0.0, 10.0))  # the origin is traced: no recompile
    assert vm.voxel_size == pytest.approx(8.0)
    occ = vm.occupancy()
    c = vm.centers()
    assert c.shape == (occ.sum(), 3)
    np.testing.assert_allclose(c[0], np.asarray(vm.origin) + (np.argwhere(occ)[0] + 0.5) * 8.0, atol=1e-4)
    lo, hi = vm.bounds()
    assert np.all(lo >= -256.0) and np.all(hi <= 256.0 + 10.0)
    rows = vm.count_table()
    assert [r["level"] for r in rows] == list(range(7))
    assert rows[0]["gray"] == 1
    for lv in range(1, 7):
        coords, col = vm.octants(lv)
        assert (col >= 0).all() and len(coords) == 8 * rows[lv - 1]["gray"]
        assert sum(rows[lv][k] for k in ("black", "gray", "white")) == len(col)
    mesh = vm.to_trimesh()
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(occ.sum() * 8.0 ** 3, rel=1e-6)


def test_numpy_carve_agrees():
    cams, masks, _ = small_masks(SIM[1] if SIM else "spread")
    ref = np.asarray(C.carve_dense(masks, cams, level=6))
    got = C.carve_numpy(masks, cams, level=6)
    # float64 vs float32: only voxels with a rectangle edge within rounding of a pixel edge
    assert (got != ref).sum() <= max(2, ref.sum() // 1000)


# --------------------------------------------------------------------------- the command


def test_cli_writes_mesh(tmp_path, capsys):
    if _sim is None:
        pytest.skip("needs jaxhand.sim")
    cap = tmp_path / "cap"
    _sim.simulate_capture(cap, pose="fist", cameras=small_rig("4view"))
    out = tmp_path / "voxels.ply"
    assert C.main([str(cap), "--level", "6", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "level" in text and "gray" in text and "ms" in text
    import trimesh

    mesh = trimesh.load(out)
    assert len(mesh.faces) > 0
    assert C.main([str(tmp_path / "missing")]) == 2
