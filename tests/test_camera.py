import json

import cv2
import numpy as np
import pytest

from jaxhand import CameraError
from jaxhand.camera import (cameras_from_dicts, cameras_to_dicts, make_camera, project, rig,
                            ring_rig)


def _rand_cam(rng, dist=True, name="cam"):
    rv = rng.normal(0, 0.3, 3)
    R, _ = cv2.Rodrigues(rv)
    t = np.array([rng.normal(0, 20), rng.normal(0, 20), 600 + rng.normal(0, 30)])
    K = np.array([[800 + rng.normal(0, 20), 0.0, 320 + rng.normal(0, 5)],
                  [0, 790 + rng.normal(0, 20), 240 + rng.normal(0, 5)], [0, 0, 1]])
    d = np.array([-0.2, 0.05, 0.001, -0.002, 0.01]) * rng.uniform(0.5, 1.5) if dist else np.zeros(5)
    return make_camera(K, R, t, dist=d, name=name)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_matches_cv2(seed):
    rng = np.random.default_rng(seed)
    cam = _rand_cam(rng)
    pts = rng.normal(0, 80, (500, 3))
    uv, z = project(cam, pts)
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(np.asarray(cam.R, np.float64))[0],
                               np.asarray(cam.t, np.float64), np.asarray(cam.K, np.float64),
                               np.asarray(cam.dist, np.float64))
    np.testing.assert_allclose(np.asarray(uv), ref[:, 0], atol=1e-3)
    xc = pts @ np.asarray(cam.R, np.float64).T + np.asarray(cam.t, np.float64)
    np.testing.assert_allclose(np.asarray(z), xc[:, 2], rtol=1e-5)


def test_rigs_look_at_centre():
    for name in ("3view", "4view", "ring5"):
        cams = rig(name)
        for c in cams:
            uv, z = project(c, np.zeros((1, 3)))
            np.testing.assert_allclose(np.asarray(uv)[0], [319.5, 239.5], atol=1e-3)
            assert abs(float(z[0]) - 600.0) < 1e-2
            # world up (+Z) appears upward (smaller v) except in the top view
            uv2, _ = project(c, np.array([[0, 0, 50.0]]))
            if c.name != "top":
                assert float(uv2[0, 1]) < 239.5
    assert [c.name for c in rig("3view")] == ["front", "side", "top"]
    assert len(ring_rig(8)) == 8


def test_front_camera_sees_palm(hand):
    front = rig("3view")[0]
    # palm normal points toward the front camera: palm (-z hand) is toward -Y world
    R = np.asarray(front.R)
    assert R[2] @ np.array([0, 1.0, 0]) > 0.99  # the camera looks along +Y


def test_json_roundtrip():
    rng = np.random.default_rng(3)
    cams = [_rand_cam(rng, name=f"c{i}") for i in range(3)]
    d = json.loads(json.dumps(cameras_to_dicts(cams)))
    back = cameras_from_dicts(d)
    for a, b in zip(cams, back):
        for f in ("K", "dist", "R", "t"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
        assert (a.name, a.width, a.height) == (b.name, b.width, b.height)


@pytest.mark.parametrize("field,value,msg", [
    ("R", [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "not a rotation"),
    ("t", [0, float("nan"), 0], "NaN"),
    ("K", [[1, 0], [0, 1]], "shape"),
    ("dist", [0, 0, 0], "shape"),
    ("K", [[800, 0.5, 320], [0, 800, 240], [0, 0, 1]], "skew"),
])
def test_bad_camera_fields(field, value, msg):
    d = cameras_to_dicts(rig("3view"))[:1]
    d[0][field] = value
    with pytest.raises(CameraError, match=msg):
        cameras_from_dicts(d)


def test_unknown_and_missing_keys():
    d = cameras_to_dicts(rig("3view"))[:1]
    d[0]["distortion"] = d[0].pop("dist")
    with pytest.raises(CameraError, match="unknown key"):
        cameras_from_dicts(d)
    d = cameras_to_dicts(rig("3view"))[:1]
    del d[0]["K"]
    with pytest.raises(CameraError, match="missing"):
        cameras_from_dicts(d)
    with pytest.raises(CameraError, match="unknown rig"):
        rig("5view")
