"""Capture folders: round trip, every malformed part gives a CaptureError naming it, atomic writes."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from jaxhand import capture as capture_format
from jaxhand import files, io
from jaxhand.camera import cameras_to_dicts, rig
from jaxhand.errors import CaptureError, JaxhandError

# The 31 DOF names of issue 2, spelled out here so these tests do not depend on jaxhand.hand.
NAMES = (["wrist_tx", "wrist_ty", "wrist_tz", "wrist_rx", "wrist_ry", "wrist_rz",
          "thumb_cm_flex", "thumb_cm_abd", "thumb_mp_flex", "thumb_mp_abd", "thumb_ip_flex"]
         + [f"{f}_{j}" for f in ("index", "middle", "ring", "little")
            for j in ("cm_flex", "mp_flex", "mp_abd", "pip_flex", "dip_flex")])

W, H = 64, 48


def small_cams(n=3):
    from jaxhand.camera import make_camera

    return [make_camera(np.asarray(c.K) * [[0.1], [0.1], [1]], c.R, c.t, dist=[0.01, 0, 0, 0, 0],
                        name=c.name, width=W, height=H) for c in rig("3view")[:n]]


def masks(n_frames=2, n=3, seed=0):
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(n_frames):
        m = np.zeros((n, H, W), np.uint8)
        m[:, 10 + i:30, 20:40 + i] = 255
        m[rng.random(m.shape) < 0.02] = 255
        out[f"{i:06d}"] = m
    return out


def a_pose(seed=1):
    """A pose vector: wrist translation in mm, 28 angles in radians."""
    return np.concatenate([[10.0, -20.0, 30.0], np.random.default_rng(seed).uniform(-0.5, 0.5, 28)])


@pytest.fixture
def capture(tmp_path):
    cams = small_cams()
    p = tmp_path / "cap"
    truth = {"pose": io.pose_to_dict(a_pose(), NAMES), "fingertips_mm": {"index": [1.0, 2.0, 3.0]}}
    io.write_capture(p, cams, masks(), truth=truth, workspace={"center": [0, 0, 10], "size": 512})
    return p


def no_temp_files(folder: Path):
    return [p for p in folder.rglob("*") if p.name.startswith(".")] == []


# ------------------------------------------------------------------ round trips


def test_roundtrip_masks(capture):
    cap = io.read_capture(capture)
    cams = small_cams()
    assert cap.camera_names == ["front", "side", "top"]
    assert cap.frames == ["000000", "000001"]
    assert not cap.is_color and len(cap) == 2
    assert cap.workspace == {"center": [0.0, 0.0, 10.0], "size": 512.0}
    assert cameras_to_dicts(cap.cameras) == cameras_to_dicts(cams)
    for fr, m in masks().items():
        np.testing.assert_array_equal(cap.image(fr), m)
        np.testing.assert_array_equal(cap.masks(fr), m)
    np.testing.assert_array_equal(cap.image("000001", camera="side"), masks()["000001"][1])
    np.testing.assert_allclose(cap.truth_pose("000000", NAMES), a_pose(), atol=1e-12)
    assert cap.truth_for("000001")["fingertips_mm"]["index"] == [1.0, 2.0, 3.0]
    assert no_temp_files(capture.parent)


def test_roundtrip_colour_sequence_truth_and_backgrounds(tmp_path):
    cams = small_cams(2)
    rng = np.random.default_rng(3)
    frames = {f"f{i}": rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8) for i in (1, 2, 10)}
    bg = rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8)
    truth = {"frames": {"f2": {"pose": io.pose_to_dict(a_pose(2), NAMES)}, "f10": {"meta": {"k": 1}}}}
    io.write_capture(tmp_path / "c", cams, frames, truth=truth, backgrounds=bg)
    cap = io.read_capture(tmp_path / "c")
    assert cap.is_color and cap.frames == ["f1", "f2", "f10"]  # natural order
    for fr, im in frames.items():
        np.testing.assert_array_equal(cap.image(fr), im)  # RGB in memory, exact (PNG)
    np.testing.assert_array_equal(cap.background(), bg)
    assert cap.truth_for("f1") is None
    np.testing.assert_allclose(cap.truth_pose("f2", NAMES), a_pose(2), atol=1e-12)
    assert cap.truth_pose("f10", NAMES) is None


@pytest.mark.parametrize("exchange", [True, False])
def test_rewrite_replaces_old_capture(capture, monkeypatch, exchange):
    if not exchange:  # the two-rename fallback used where renameat2 is missing
        monkeypatch.setattr(files, "_exchange", lambda a, b: False)
    io.write_capture(capture, small_cams(), {"a": masks()["000000"]})
    cap = io.read_capture(capture)
    assert cap.frames == ["a"] and cap.truth is None and cap.workspace is None
    assert no_temp_files(capture.parent)


def test_pose_dict_units_and_errors():
    pose = a_pose()
    d = io.pose_to_dict(pose, NAMES)
    assert d["wrist_tx"] == 10.0 and math.isclose(d["index_mp_flex"], math.degrees(pose[12]))
    np.testing.assert_allclose(io.pose_from_dict(d, NAMES), pose, atol=1e-12)
    np.testing.assert_allclose(io.pose_from_dict({k: math.radians(v) if not k.startswith("wrist_t") else v
                                                  for k, v in d.items()}, NAMES, angles="rad"), pose)
    bad = dict(d)
    bad["index_mp_flx"] = bad.pop("index_mp_flex")
    with pytest.raises(CaptureError, match="index_mp_flx.*did you mean 'index_mp_flex'"):
        io.pose_from_dict(bad, NAMES)
    del d["ring_dip_flex"]
    with pytest.raises(CaptureError, match="missing.*ring_dip_flex"):
        io.pose_from_dict(d, NAMES)
    with pytest.raises(CaptureError, match="shape"):
        io.pose_to_dict(pose[:5], NAMES)
    with pytest.raises(CaptureError, match="NaN"):
        io.pose_to_dict(np.full(31, np.nan), NAMES)


# ------------------------------------------------------------------ malformed captures


def edit_json(path, fn):
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def _cam0(d):
    return d["cameras"][0]


MALFORMED = {
    "no cameras.json": (lambda p: (p / "cameras.json").unlink(), "no cameras.json"),
    "bad JSON": (lambda p: (p / "cameras.json").write_text('{"units": "mm",\n "cameras": [\n}'),
                 r"invalid JSON at line 3"),
    "units": (lambda p: edit_json(p / "cameras.json", lambda d: d.update(units="m")), "'units' is 'm'"),
    "top-level typo": (lambda p: edit_json(p / "cameras.json", lambda d: d.update(workspce=d.pop("workspace"))),
                       "unknown key 'workspce'; did you mean 'workspace'"),
    "camera key typo": (lambda p: edit_json(p / "cameras.json", lambda d: _cam0(d).update(dits=_cam0(d).pop("dist"))),
                        "camera 'front': unknown key 'dits'; did you mean 'dist'"),
    "R not rotation": (lambda p: edit_json(p / "cameras.json", lambda d: _cam0(d).update(R=[[1, 0, 0], [0, 2, 0], [0, 0, 1]])),
                       "camera 'front'.*'R' is not a rotation"),
    "NaN in t": (lambda p: edit_json(p / "cameras.json", lambda d: d["cameras"][1].update(t=[0.0, float("nan"), 600.0])),
                 "camera 'side'.*'t' contains NaN"),
    "NaN workspace": (lambda p: edit_json(p / "cameras.json", lambda d: d["workspace"].update(center=[0, float("nan"), 0])),
                      r"workspace.center: contains NaN"),
    "workspace typo": (lambda p: edit_json(p / "cameras.json", lambda d: d["workspace"].update(szie=1)),
                       "workspace: unknown key 'szie'; did you mean 'size'"),
    "missing folder": (lambda p: (p / "side").rename(p / "sdie"), "missing folder 'side'.*found folder 'sdie'"),
    "frame missing in one camera": (lambda p: (p / "top" / "000001.png").unlink(), "camera 'top' lacks frame.*000001"),
    "image size": (lambda p: io.write_image_atomic(p / "side" / "000000.png", np.zeros((H, W + 1), np.uint8)),
                   r"side/000000.png: image is 65x48.*camera 'side' is 64x48"),
    "non-image file": (lambda p: (p / "front" / "notes.txt").write_text("x"), "'notes.txt' is not an image"),
    "corrupt png": (lambda p: (p / "front" / "000000.png").write_bytes(b"not a png"), "000000.png: not a PNG"),
    "empty": (lambda p: [f.unlink() for c in ("front", "side", "top") for f in (p / c).iterdir()], "empty capture"),
    "mixed kinds": (lambda p: io.write_image_atomic(p / "front" / "000000.png", np.zeros((H, W, 3), np.uint8)),
                    "mixed image kinds"),
    "truth pose typo": (lambda p: edit_json(p / "truth.json", lambda d: d["pose"].update(index_mp_flx=d["pose"].pop("index_mp_flex"))),
                        None),
    "truth units": (lambda p: edit_json(p / "truth.json", lambda d: d["pose_units"].update(angles="grad")),
                    "pose_units.angles is 'grad'"),
    "truth key typo": (lambda p: edit_json(p / "truth.json", lambda d: d.update(fingertips=d.pop("fingertips_mm"))),
                       "unknown key 'fingertips'; did you mean 'fingertips_mm'"),
    "truth finger": (lambda p: edit_json(p / "truth.json", lambda d: d["fingertips_mm"].update(pinky=[0, 0, 0])),
                     "fingertips_mm: unknown key 'pinky'"),
    "truth NaN": (lambda p: edit_json(p / "truth.json", lambda d: d["pose"].update(wrist_tx=float("nan"))),
                  "pose.wrist_tx: value is nan"),
    "truth unknown frame": (lambda p: (p / "truth.json").write_text(json.dumps(
        {"pose_units": io.POSE_UNITS, "frames": {"000002": {"fingertips_mm": {}}}})), "frames.000002 is not a frame"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_capture_is_named(capture, case):
    breaker, pattern = MALFORMED[case]
    if case == "truth pose typo":
        pattern = "unknown DOF name 'index_mp_flx'; did you mean 'index_mp_flex'"
    breaker(capture)
    with pytest.raises(CaptureError, match=pattern) as info:
        io.read_capture(capture)
    assert isinstance(info.value, JaxhandError)


def test_truth_pose_names_checked_on_use(capture):
    edit_json(capture / "truth.json", lambda d: d["pose"].update(index_mp_flx=d["pose"].pop("index_mp_flex")))
    with pytest.raises(CaptureError, match="truth.json.*did you mean 'index_mp_flex'"):
        io.read_capture(capture)


def test_unknown_frame_and_camera(capture):
    cap = io.read_capture(capture)
    with pytest.raises(CaptureError, match="no frame '00001'; did you mean"):
        cap.image("00001")
    with pytest.raises(CaptureError, match="no camera 'left'"):
        cap.image("000000", camera="left")


def test_write_capture_rejects_bad_input(tmp_path):
    cams = small_cams()
    with pytest.raises(CaptureError, match="empty capture"):
        io.write_capture(tmp_path / "x", cams, {})
    with pytest.raises(CaptureError, match="2 images for 3 cameras"):
        io.write_capture(tmp_path / "x", cams, {"a": np.zeros((2, H, W), np.uint8)})
    with pytest.raises(CaptureError, match="camera 'front': image is 10x10"):
        io.write_capture(tmp_path / "x", cams, {"a": np.zeros((3, 10, 10), np.uint8)})
    with pytest.raises(CaptureError, match="dtype float64"):
        io.write_capture(tmp_path / "x", cams, {"a": np.zeros((3, H, W))})
    with pytest.raises(CaptureError, match="frame name '../a'"):
        io.write_capture(tmp_path / "x", cams, {"../a": np.zeros((3, H, W), np.uint8)})
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "precious.txt").write_text("keep")
    with pytest.raises(CaptureError, match="refusing to replace"):
        io.write_capture(tmp_path / "x", cams, masks())
    assert (tmp_path / "x" / "precious.txt").read_text() == "keep"
    assert no_temp_files(tmp_path)


# ------------------------------------------------------------------ atomicity


def test_json_atomic_and_strict(tmp_path):
    p = tmp_path / "r.json"
    io.write_json_atomic(p, {"a": np.arange(3), "b": np.float32(1.5), "c": (1, 2)})
    assert json.loads(p.read_text()) == {"a": [0, 1, 2], "b": 1.5, "c": [1, 2]}
    with pytest.raises(CaptureError, match=r"r.json.x.y\[1\]: value is nan"):
        io.write_json_atomic(p, {"x": {"y": [0.0, float("nan")]}})
    assert json.loads(p.read_text())["b"] == 1.5  # old file intact
    assert sorted(os.listdir(tmp_path)) == ["r.json"]


def test_failure_mid_write_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "img.png"
    io.write_image_atomic(p, np.full((4, 5), 7, np.uint8))

    def boom(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        io.write_image_atomic(p, np.zeros((4, 5), np.uint8))
    monkeypatch.undo()
    np.testing.assert_array_equal(io.read_image(p), np.full((4, 5), 7, np.uint8))
    assert sorted(os.listdir(tmp_path)) == ["img.png"]


def test_failure_mid_capture_keeps_old_capture(capture, monkeypatch):
    before = io.read_capture(capture).frames
    calls = {"n": 0}
    real = io.write_image_atomic

    def flaky(path, img):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("disk full")
        return real(path, img)

    monkeypatch.setattr(capture_format, "write_image_atomic", flaky)  # where write_capture looks it up
    with pytest.raises(OSError):
        io.write_capture(capture, small_cams(), {"z": masks()["000000"], "y": masks()["000001"]})
    monkeypatch.undo()
    assert io.read_capture(capture).frames == before
    assert no_temp_files(capture.parent)


def test_atomic_files_get_the_ordinary_mode(tmp_path):
    """A file written through a temporary file has the mode any new file gets (the
    temporary file's own 0600 does not leak into results people share)."""
    umask = os.umask(0o022)
    os.umask(umask)
    p = files.write_json_atomic(tmp_path / "r.json", {"a": 1})
    assert (os.stat(p).st_mode & 0o777) == (0o666 & ~umask)
