"""Rig calibration on synthetic board images rendered through known cameras (distortion included).

Tolerances (issue 6 section 1), checked on the paper's 4-view rig with per-camera lens
distortion, 16 board poses (9x6 corners, 25 mm squares), images supersampled 3x3, blurred
0.6 px, noise 2 grey levels:
  focal length within 0.5 %, principal point within 2 px, rotation within 0.2 deg, camera
  centre within 1 mm (worlds matched exactly: the truth is expressed in the first board
  pose, the calibration's default world), projection of a 200 mm workspace cube within
  0.5 px, RMS reprojection error below 0.5 px.
"""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from jaxhand import calibrate as C
from jaxhand import io
from jaxhand.capture import read_cameras
from jaxhand.errors import CameraError, JaxhandError

BOARD = C.Board(9, 6, 25.0)


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    root = tmp_path_factory.mktemp("calib")
    paths = C.make_example(root, rig_name="4view", n_poses=16, board=BOARD, seed=0)
    names, frames, sizes, det = C.detect_folder(paths["board_dir"], BOARD)
    return {"root": root, **paths, "names": names, "frames": frames, "sizes": sizes, "det": det}


def test_cli_recovers_the_rig(example, capsys):
    out = example["root"] / "cameras.json"
    rc = C.main([str(example["board_dir"]), "--out", str(out), "--board", "9x6", "--square", "25",
                 "--truth", str(example["true_cameras"]), "--workspace", "300"])
    printed = capsys.readouterr().out
    assert rc == 0 and "rms px" in printed and "same world frame" in printed
    cams, ws = read_cameras(out)  # valid capture format
    assert ws["size"] == 300.0
    true = read_cameras(example["true_cameras"])[0]
    by_name = {c.name: c for c in true}
    cmp = C.compare_cameras(cams, [by_name[c.name] for c in cams], align=False)
    for name, d in cmp.items():
        assert d["focal_rel"] < 0.005, (name, d)
        assert d["pp_px"] < 2.0, (name, d)
        assert d["rot_deg"] < 0.2, (name, d)
        assert d["trans_mm"] < 1.0, (name, d)
        assert d["proj_px"] < 0.5, (name, d)


def test_reprojection_error_and_world(example):
    res = C.calibrate_rig(example["det"], example["sizes"], BOARD, camera_names=example["names"])
    assert res.world == "board pose of frame '0000'"
    assert set(res.rms_px) == {"front", "side", "top", "oblique"}
    for n in res.rms_px:
        assert res.rms_px[n] < 0.5 and res.n_views[n] >= 6
        assert res.rms_px[n] <= res.initial_rms_px[n] * 1.5  # joint fit ~ as tight as per-camera ones
    R0, t0 = res.board_poses["0000"]
    np.testing.assert_allclose(R0, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t0, 0, atol=1e-12)
    # a camera as the world: same rig up to that choice
    res_c = C.calibrate_rig(example["det"], example["sizes"], BOARD, camera_names=example["names"], world="top")
    top = {c.name: c for c in res_c.cameras}["top"]
    np.testing.assert_allclose(np.asarray(top.R), np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.asarray(top.t), 0, atol=1e-4)
    cmp = C.compare_cameras(res_c.cameras, res.cameras, align=True)
    assert max(d["rot_deg"] for d in cmp.values()) < 0.01 and max(d["trans_mm"] for d in cmp.values()) < 0.05
    assert "side" in res.report() and "world frame" in res.report()


def test_rendered_corners_match_projection():
    """The renderer and the detector agree with cv2.projectPoints (distortion included)."""
    cams = C.example_cameras("4view", 3)[:2]
    poses = C.example_board_poses(cams, 2, BOARD, seed=3)[:1]
    imgs = C.render_board_images(cams, poses, BOARD, seed=1)
    R, t = poses[0]
    for cam, stack in zip(cams, imgs):
        found = C.detect_corners(stack[0], BOARD)
        assert found is not None, cam.name
        Xw = BOARD.object_points() @ R.T + t
        uv, _ = cv2.projectPoints(Xw, cv2.Rodrigues(np.asarray(cam.R, np.float64))[0], np.asarray(cam.t, np.float64),
                                  np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64))
        err = np.linalg.norm(found - uv.reshape(-1, 2), axis=1)
        assert err.mean() < 0.1 and err.max() < 0.4, (cam.name, err.mean(), err.max())


def test_corner_order_is_canonical():
    """The same board turned by 180 degrees in the image gets the same corner numbering."""
    cams = C.example_cameras("3view", 0)[:1]
    img = C.render_board_images(cams, C.example_board_poses(cams, 1, BOARD, seed=5), BOARD)[0][0]
    a = C.detect_corners(img, BOARD)
    b = C.detect_corners(np.ascontiguousarray(img[::-1, ::-1]), BOARD)
    h, w = img.shape
    np.testing.assert_allclose(np.stack([w - 1 - b[:, 0], h - 1 - b[:, 1]], 1), a, atol=0.05)


def test_bundle_adjustment_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    intr = np.array([[800, 805, 320, 240, -0.2, 0.1, 1e-3, -2e-3, 0.05], [700, 700, 300, 250, 0.1, -0.05, 0, 1e-3, 0]])
    ext = np.concatenate([rng.normal(0, 0.5, (2, 3)), rng.normal(0, 30, (2, 3)) + [0, 0, 600]], 1)
    brd = np.concatenate([rng.normal(0, 0.5, (3, 3)), rng.normal(0, 30, (3, 3))], 1)
    oc, of = rng.integers(0, 2, 12), rng.integers(0, 3, 12)
    P = np.c_[rng.uniform(-100, 100, (12, 2)), np.zeros(12)]
    uv, d_intr, d_ext, d_brd = C.project_corners_jacobian(intr, ext, brd, oc, of, P)
    np.testing.assert_array_equal(uv, C.project_corners(intr, ext, brd, oc, of, P))
    h = 1e-6
    for arr_i, idx_of, dmat in ((0, oc, d_intr), (1, oc, d_ext), (2, of, d_brd)):
        base = [intr, ext, brd]
        for row in range(base[arr_i].shape[0]):
            for col in range(base[arr_i].shape[1]):
                plus = [a.copy() for a in base]
                minus = [a.copy() for a in base]
                plus[arr_i][row, col] += h
                minus[arr_i][row, col] -= h
                num = (C.project_corners(*plus, oc, of, P) - C.project_corners(*minus, oc, of, P)) / (2 * h)
                ana = np.where((idx_of == row)[:, None], dmat[:, :, col], 0.0)
                np.testing.assert_allclose(ana, num, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max()))


def test_huber_scale_gives_the_huber_cost_and_its_jacobian():
    """The scaled residual pair s r has |s r|^2 = Huber(|r|) and Jacobian s J + c r (r^T J),
    checked on a linear r(p) = r0 + J p with corners on both sides of the threshold."""
    rng = np.random.default_rng(1)
    k = 1.0
    r0 = rng.normal(0, 1.5, (40, 2))
    J = rng.normal(0, 1, (40, 2, 3))
    e = np.linalg.norm(r0, axis=1)
    assert (e > k).sum() >= 10 and (e <= k).sum() >= 10
    s, c = C.huber_scale(r0, k)
    np.testing.assert_allclose(np.sum((s[:, None] * r0) ** 2, 1), np.where(e <= k, e * e, 2 * k * e - k * k), rtol=1e-12)
    ana = s[:, None, None] * J + c[:, None, None] * r0[:, :, None] * (r0[:, None, :] @ J)

    def scaled(p):
        r = r0 + J @ p
        return C.huber_scale(r, k)[0][:, None] * r

    h = 1e-6
    num = np.stack([(scaled(h * np.eye(3)[i]) - scaled(-h * np.eye(3)[i])) / (2 * h) for i in range(3)], -1)
    np.testing.assert_allclose(ana, num, rtol=1e-6, atol=1e-8)


def test_huber_loss_resists_outlying_corners(example):
    """Twelve corners of three side views moved by 8 px (a misdetection): with the Huber
    loss (the default, 1 px) the rig stays within the accuracy bound of the clean data
    (measured: workspace projection within 0.17 px); plain least squares does not (2.3 px)."""
    rng = np.random.default_rng(0)
    det = dict(example["det"])
    for key in [k for k in det if k[0] == "side"][:3]:
        c = det[key].copy()
        c[rng.choice(len(c), 4, replace=False)] += 8.0
        det[key] = c
    true = {c.name: c for c in read_cameras(example["true_cameras"])[0]}

    def worst_projection(huber_px):
        cams = C.calibrate_rig(det, example["sizes"], BOARD, camera_names=example["names"], huber_px=huber_px).cameras
        return max(d["proj_px"] for d in C.compare_cameras(cams, [true[c.name] for c in cams], align=False).values())

    assert worst_projection(1.0) < 0.5
    assert worst_projection(None) > 1.0


# ------------------------------------------------------------------ errors


def test_board_not_found_anywhere(tmp_path):
    for cam in ("a", "b"):
        for k in range(2):
            io.write_image_atomic(tmp_path / cam / f"{k}.png", np.full((48, 64), 128, np.uint8))
    with pytest.raises(CameraError, match=r"board \(9x6 inner corners\) was not found in any image"):
        C.calibrate_folder(tmp_path, BOARD)


def test_camera_never_sees_board(example):
    sizes = dict(example["sizes"], extra=(640, 480))
    with pytest.raises(CameraError, match="camera 'extra' never sees the board"):
        C.calibrate_rig(example["det"], sizes, BOARD, camera_names=example["names"] + ["extra"])


def test_camera_not_linked_and_too_few_views(example):
    det = {(n, f if n != "side" else f"side-{f}"): c for (n, f), c in example["det"].items()}
    with pytest.raises(CameraError, match=r"\['side'\] share no board view"):
        C.calibrate_rig(det, example["sizes"], BOARD, camera_names=example["names"])
    few = {k: v for k, v in example["det"].items() if k[0] != "top" or k[1] in ("0001", "0002")}
    with pytest.raises(CameraError, match="camera 'top' sees the board in only"):
        C.calibrate_rig(few, example["sizes"], BOARD, camera_names=example["names"])
    with pytest.raises(CameraError, match="world 'left'"):
        C.calibrate_rig(example["det"], example["sizes"], BOARD, camera_names=example["names"], world="left")


def test_board_spec_errors():
    with pytest.raises(CameraError, match="one count of inner corners must be odd"):
        C.Board(8, 6)
    with pytest.raises(CameraError, match="COLSxROWS"):
        C.Board.parse("nine-by-six")
    assert C.Board.parse("7x4", 30).object_points()[-1].tolist() == [180.0, 90.0, 0.0]


def test_cli_errors_and_module_entry(tmp_path, capsys):
    assert C.main([str(tmp_path / "missing"), "--out", str(tmp_path / "c.json")]) == 2
    assert "board image folder not found" in capsys.readouterr().err
    r = subprocess.run([sys.executable, "-m", "jaxhand.calibrate", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--make-example" in r.stdout
    assert isinstance(CameraError("x"), JaxhandError)


def _occupancy_agreement(a, b):
    """IoU of two dense occupancies and the fraction of voxels where they differ."""
    inter = np.logical_and(a, b).sum()
    union = np.logical_or(a, b).sum()
    return inter / union, np.logical_xor(a, b).mean()


def test_carving_with_recovered_cameras_matches_true(example):
    """Hand silhouettes rendered through the true (distorted) cameras, carved with the
    recovered cameras and with the true ones, at 2 mm voxels: the voxel models agree to
    IoU >= 0.99 (measured 0.998: a recovered rig reprojects within 0.5 px, a fraction of a
    voxel's footprint, so only border voxels may flip). A rig with one camera turned 0.5
    deg fails the same bound (IoU ~0.79), so the bound measures calibration quality."""
    from jaxhand.camera import make_camera, rig
    from jaxhand.carve import carve
    from jaxhand.hand import default_hand
    from jaxhand.hand.model import matrix_to_rotvec, rotvec_to_matrix
    from jaxhand.sim import named_pose, render_silhouettes

    true = read_cameras(example["true_cameras"])[0]
    est = C.calibrate_rig(example["det"], example["sizes"], BOARD, camera_names=example["names"]).cameras
    est = [{c.name: c for c in est}[c.name] for c in true]
    # The truth is expressed in the first board pose; the rig preset's world (where the
    # sim's poses live) maps to it by X_b = R0^T (X_w - t0), found from any camera.
    c_w, c_b = rig("4view")[0], true[0]
    R0 = np.asarray(c_w.R, np.float64).T @ np.asarray(c_b.R, np.float64)
    t0 = np.asarray(c_w.R, np.float64).T @ (np.asarray(c_b.t, np.float64) - np.asarray(c_w.t, np.float64))
    hand = default_hand()
    pose = named_pose("pinch").astype(np.float64)
    pose[3:6] = matrix_to_rotvec(R0.T @ np.asarray(rotvec_to_matrix(np.asarray(pose[3:6], np.float32)), np.float64))
    pose[0:3] = R0.T @ (pose[0:3] - t0)
    center = tuple(R0.T @ (np.zeros(3) - t0))
    masks = render_silhouettes(hand, pose.astype(np.float32), true)
    assert all(m.sum() > 2000 for m in masks)  # the hand is well inside every view

    def occ(cams):
        return carve(masks, cams, level=7, center=center, size=256.0).occupancy()

    o_true = occ(true)
    assert o_true.sum() > 20000  # ~2 mm voxels of a hand: the comparison is not vacuous
    iou, diff = _occupancy_agreement(occ(est), o_true)
    assert iou >= 0.99, (iou, diff)
    bad = list(est)
    c = bad[1]
    turn = np.asarray(rotvec_to_matrix(np.asarray([0.0, np.radians(0.5), 0.0], np.float32)), np.float64)
    bad[1] = make_camera(c.K, turn @ np.asarray(c.R, np.float64), turn @ np.asarray(c.t, np.float64),
                         dist=c.dist, name=c.name, width=c.width, height=c.height)
    iou_bad, _ = _occupancy_agreement(occ(bad), o_true)
    assert iou_bad < 0.99, iou_bad
    print(f"IoU recovered {iou:.4f} (voxels differing {diff:.2e}), one camera turned 0.5 deg {iou_bad:.4f}")
