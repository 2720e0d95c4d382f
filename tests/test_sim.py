import numpy as np
import pytest

from jaxhand import JaxhandError
from jaxhand.camera import rig
from jaxhand.sim import (Degradation, degrade, main, named_pose, random_poses, rasterize,
                         render_color, render_silhouettes)


def _ray_reference(hand, pose, cam, n=1500, seed=0, mask=None):
    """Independent reference: trimesh ray casting through sampled pixel centres."""
    import jax.numpy as jnp
    import trimesh
    from jaxhand.hand import skin
    v = np.asarray(skin(hand, jnp.asarray(pose)), np.float64)
    tm = trimesh.Trimesh(v, hand.faces, process=False)
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(mask)
    # half the samples near the hand (its bounding box), so the boundary is well covered
    u = rng.integers(xs.min() - 3, xs.max() + 4, n)
    w = rng.integers(ys.min() - 3, ys.max() + 4, n)
    K, R, t = (np.asarray(a, np.float64) for a in (cam.K, cam.R, cam.t))
    d = np.linalg.solve(K, np.stack([u, w, np.ones(n)]).astype(np.float64)).T @ R
    o = np.repeat((-R.T @ t)[None], n, 0)
    return u, w, tm.ray.intersects_any(o, d)


@pytest.mark.parametrize("pose", ["paper-mp10", "fist", "pinch"])
def test_silhouettes_match_ray_casting(hand, cams4, pose):
    p = named_pose(pose)
    masks = render_silhouettes(hand, p, cams4)
    assert masks.shape == (4, 480, 640) and masks.dtype == np.uint8
    assert set(np.unique(masks)) == {0, 255}
    for i, cam in enumerate(cams4):
        u, w, hit = _ray_reference(hand, p, cam, seed=i, mask=masks[i])
        mine = masks[i][w, u] > 0
        # exact up to float rounding of pixel centres lying on an edge
        assert (hit == mine).mean() >= 0.999, (cam.name, (hit != mine).sum())


def test_rasterize_pixel_centre_rule():
    # a square from 1.5 to 4.5 covers the centres 2, 3, 4
    uv = np.array([[1.5, 1.5], [4.5, 1.5], [4.5, 4.5], [1.5, 4.5]])
    faces = np.array([[0, 3, 2], [0, 2, 1]])  # counter-clockwise in an image (y down)
    m = rasterize(uv, faces, 8, 8, cull=False)
    assert np.array_equal(np.nonzero(m.any(0))[0], [2, 3, 4])
    assert np.array_equal(np.nonzero(m.any(1))[0], [2, 3, 4])


def test_rasterize_matches_a_point_in_triangle_reference():
    """Random triangles (some with pixel centres exactly on their edges, some partly off
    the image) against a brute-force test of every pixel centre: barycentric signs, with
    rows closed and each row's span closed at both ends. A flat triangle lying on a row
    draws nothing (it crashed the rasteriser before)."""
    rng = np.random.default_rng(5)
    W, H = 23, 17
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    for k in range(60):
        tri = rng.uniform(-4, 26, (3, 2))
        if k % 2:
            tri = np.round(tri * 2) / 2  # centres on edges and corners
        (x0, y0), (x1, y1), (x2, y2) = tri
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if abs(area) < 1e-6:
            continue
        d = lambda ax, ay, bx, by: (bx - ax) * (yy - ay) - (by - ay) * (xx - ax)  # noqa: E731
        s = np.sign(area)
        e = [s * d(x0, y0, x1, y1), s * d(x1, y1, x2, y2), s * d(x2, y2, x0, y0)]
        ref = (e[0] >= -1e-9) & (e[1] >= -1e-9) & (e[2] >= -1e-9)
        got = rasterize(tri, np.array([[0, 1, 2]]), W, H, cull=False) > 0
        # A centre on an edge may fall either way by float rounding: compare off the edges.
        near = np.min(np.abs(np.stack(e)), 0) / np.hypot(*(tri[[1, 2, 0]] - tri).T).max() < 1e-6
        assert np.array_equal(got[~near], ref[~near]), k
    flat = np.array([[1.0, 3.0], [6.0, 3.0], [9.0, 3.0]])
    assert not rasterize(flat, np.array([[0, 1, 2]]), W, H, cull=False).any()


def test_random_poses_within_limits(hand):
    P = random_poses(20, seed=3, spread=0.8)
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    assert P.shape == (20, 31)
    assert np.all(P[:, 6:] >= lo[6:] - 1e-6) and np.all(P[:, 6:] <= hi[6:] + 1e-6)
    assert np.array_equal(P, random_poses(20, seed=3, spread=0.8))
    assert not np.array_equal(P, random_poses(20, seed=4, spread=0.8))
    with pytest.raises(JaxhandError):
        random_poses(2, spread=1.5)
    with pytest.raises(JaxhandError, match="unknown pose"):
        named_pose("paper-mp11")


def test_degradations(hand, cams4):
    m = render_silhouettes(hand, named_pose("flat"), cams4)
    area = (m > 0).sum()
    d, _ = degrade(m, Degradation(morph_px=2))
    assert (d > 0).sum() > area
    e, _ = degrade(m, Degradation(morph_px=-2))
    assert (e > 0).sum() < area
    n1, _ = degrade(m, Degradation(noise_px=1.5, seed=1))
    n2, _ = degrade(m, Degradation(noise_px=1.5, seed=1))
    assert np.array_equal(n1, n2) and not np.array_equal(n1, m)
    b, _ = degrade(m, Degradation(drop_blobs=3, blob_px=5))
    assert (b > 0).sum() < area
    _, cams = degrade(m, Degradation(calib_deg=0.5, calib_mm=1.0), cams4)
    assert not np.allclose(np.asarray(cams[0].R), np.asarray(cams4[0].R))


def test_color_frames_hold_the_mask(hand, cams4):
    p = named_pose("pinch")
    col = render_color(hand, p, cams4[:1], noise=0.0, gradient=0.0)
    m = render_silhouettes(hand, p, cams4[:1])[0] > 0
    bg = np.all(col[0] == np.array([30, 90, 190], np.uint8), axis=-1)
    assert col.shape == (1, 480, 640, 3)
    assert np.array_equal(~bg, m)


def test_sim_cli_writes_a_capture_the_loader_reads(tmp_path, hand, capsys):
    from jaxhand.io import read_capture
    out = tmp_path / "cap"
    assert main(["--pose", "fist", "--rig", "3view", "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    cap = read_capture(out)
    assert cap.camera_names == ["front", "side", "top"]
    m = cap.masks(cap.frames[0])
    ref = render_silhouettes(hand, named_pose("fist"), rig("3view"))
    assert np.array_equal(m > 0, ref > 0)
    truth = cap.truth_pose(cap.frames[0])
    np.testing.assert_allclose(truth, named_pose("fist"), atol=1e-4)
    assert main(["--pose", "nope", "--out", str(tmp_path / "x")]) == 2
