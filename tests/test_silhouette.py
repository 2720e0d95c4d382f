"""Silhouettes from colour frames: chroma key, background difference, clean-up, checks, footage."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from jaxhand import io, silhouette as sil
from jaxhand.errors import JaxhandError, SilhouetteError

H, W = 480, 640
SKIN = np.array([226.0, 176.0, 150.0])
BOARD = np.array([35.0, 75.0, 195.0])


def iou(a, b):
    a, b = a > 0, b > 0
    return np.count_nonzero(a & b) / max(1, np.count_nonzero(a | b))


def hand_shape(ss_h, ss_w, rng, *, scale=1.0, center=(0.5, 0.55)):
    """A hand-like binary mask at the supersampled size: palm ellipse, four fingers, a thumb
    and the forearm leaving through the bottom edge."""
    m = np.zeros((ss_h, ss_w), np.uint8)
    u = ss_h / 480.0 * scale  # the shapes are designed at 480 px image height
    cx, cy = center[0] * ss_w, center[1] * ss_h
    tilt = rng.uniform(-0.25, 0.25)
    rot = lambda dx, dy: (cx + dx * math.cos(tilt) - dy * math.sin(tilt), cy + dx * math.sin(tilt) + dy * math.cos(tilt))
    ip = lambda p: (int(round(p[0])), int(round(p[1])))
    cv2.ellipse(m, ip((cx, cy)), (int(62 * u), int(72 * u)), math.degrees(tilt), 0, 360, 255, -1)
    for k, (dx, length, spread) in enumerate(zip((-45, -15, 15, 45), (95, 110, 100, 80), (-0.2, -0.06, 0.06, 0.2))):
        length *= rng.uniform(0.7, 1.05)
        spread += rng.uniform(-0.08, 0.08)
        base = rot(dx * u, -55 * u)
        tip = rot(dx * u + length * u * math.sin(spread), -55 * u - length * u * math.cos(spread))
        cv2.line(m, ip(base), ip(tip), 255, int((24 - 2 * (k == 3)) * u), cv2.LINE_8)
        cv2.circle(m, ip(tip), int((12 - (k == 3)) * u), 255, -1)
    t0, ang = rot(60 * u, 20 * u), -0.9 + rng.uniform(-0.3, 0.3)
    t1 = (t0[0] + 85 * u * math.cos(ang), t0[1] + 85 * u * math.sin(ang))
    cv2.line(m, ip(t0), ip(t1), 255, int(28 * u))
    cv2.circle(m, ip(t1), int(14 * u), 255, -1)
    cv2.line(m, ip(rot(0, 50 * u)), ip((cx, ss_h + 50 * u)), 255, int(100 * u))  # forearm
    return m


def render_frame(seed=0, *, gradient=0.5, noise=4.0, shadow=0.6, blur=0.8, ss=4, shape=hand_shape,
                 **shape_kw):
    """A colour frame of a skin-coloured, shaded hand-like shape in front of a blue board.

    Lighting falls off across the image by ``gradient`` (a fraction) with a vignette, the hand
    casts a soft shadow of ``shadow`` (multiplier) on the board, the image is supersampled ``ss``
    times (anti-aliased edges), blurred by ``blur`` px and given Gaussian noise ``noise``.
    Returns ``(rgb (H, W, 3) uint8, true mask (H, W) {0, 255}, empty board rgb)``. ``shape`` is
    any ``(ss_h, ss_w, rng, **kw) -> mask`` (e.g. a future ``jaxhand.sim`` render)."""
    rng = np.random.default_rng(seed)
    mask = shape(H * ss, W * ss, rng, **shape_kw)
    # area coverage of each pixel: the anti-aliased edge a camera sees
    cover = cv2.resize(mask.astype(np.float32) / 255, (W, H), interpolation=cv2.INTER_AREA)[..., None]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ang = rng.uniform(0, 2 * math.pi)
    g = (xx / W - 0.5) * math.cos(ang) + (yy / H - 0.5) * math.sin(ang)
    light = ((1.0 - gradient * (g + 0.5)) * (1.0 - 0.25 * (((xx - W / 2) / W) ** 2 + ((yy - H / 2) / H) ** 2)))[..., None]
    # rounded-body shading from the distance to the silhouette edge
    dist = cv2.distanceTransform(np.where(cover[..., 0] >= 0.5, np.uint8(255), np.uint8(0)), cv2.DIST_L2, 5)
    shade = (0.45 + 0.55 * np.sqrt(np.clip((dist + 0.5) / 14.0, 0, 1)))[..., None]
    shadow_map = cv2.GaussianBlur(cv2.warpAffine(cover[..., 0], np.float32([[1, 0, 10], [0, 1, 6]]), (W, H)), (0, 0), 8)
    board = BOARD * (1.0 - (1.0 - shadow) * shadow_map[..., None])
    img = (cover * SKIN * shade + (1 - cover) * board) * light
    empty = BOARD * light
    if blur > 0:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur)
    img = img + rng.normal(0, noise, img.shape)
    empty = empty + rng.normal(0, noise, empty.shape)
    u8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)
    return u8(img), np.where(cover[..., 0] >= 0.5, np.uint8(255), np.uint8(0)), u8(empty)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chroma_key_iou(seed):
    img, truth, _ = render_frame(seed, gradient=0.5 + 0.1 * seed)
    mask = sil.extract_mask(img)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    assert iou(mask, truth) >= 0.97, iou(mask, truth)
    assert sil.validate_mask(mask, "front", "000000") == []


def test_raw_key_is_noisy_and_cleanup_helps():
    img, truth, _ = render_frame(3, noise=10.0, gradient=0.7)
    raw = sil.chroma_key_mask(img)
    clean = sil.clean_mask(raw)
    assert iou(clean, truth) >= 0.97 and iou(clean, truth) > iou(raw, truth)


def test_estimated_chroma_from_background_frame():
    img, truth, empty = render_frame(4, gradient=0.6)
    cfg = sil.estimate_chroma(empty)
    assert abs(cfg.hue_center - cv2.cvtColor(BOARD.astype(np.uint8)[None, None], cv2.COLOR_RGB2HSV)[0, 0, 0]) < 3
    assert iou(sil.extract_mask(img, cfg), truth) >= 0.97
    with pytest.raises(SilhouetteError, match="does not look like a blue board"):
        sil.estimate_chroma(np.random.default_rng(0).integers(0, 256, (40, 50, 3), dtype=np.uint8))


def test_background_difference_iou():
    img, truth, empty = render_frame(5, shadow=0.9, gradient=0.5)
    cfg = sil.SilhouetteConfig(method="background")
    assert iou(sil.extract_mask(img, cfg, background=empty), truth) >= 0.97
    both = sil.extract_mask(img, dataclasses.replace(cfg, method="both"), background=empty)
    assert iou(both, truth) >= 0.97
    with pytest.raises(SilhouetteError, match="needs a background"):
        sil.extract_mask(img, cfg)


def test_fill_holes_and_components():
    m = np.zeros((100, 100), np.uint8)
    m[20:80, 20:80] = 255
    m[40:43, 40:43] = 0  # pin hole: filled
    m[5:9, 90:94] = 255  # stray blob: dropped
    out = sil.clean_mask(m, sil.SilhouetteConfig(open_px=0, close_px=0))
    assert out[41, 41] == 255 and out[6, 91] == 0
    ring = np.zeros((100, 100), np.uint8)
    cv2.circle(ring, (50, 50), 30, 255, 8)  # a large hole (a pinch ring) is kept
    assert sil.clean_mask(ring)[50, 50] == 0
    assert sil.clean_mask(ring, sil.SilhouetteConfig(max_hole_fraction=None))[50, 50] == 255


def test_validate_mask_flags():
    img, truth, empty = render_frame(6)
    assert sil.validate_mask(truth, "top", "1", strict=False) == []
    with pytest.raises(SilhouetteError, match="camera 'side', frame '000007': empty mask"):
        sil.validate_mask(sil.extract_mask(empty), "side", "000007")
    big, _, _ = render_frame(7, scale=2.6, center=(0.5, 0.6))
    issues = sil.validate_mask(sil.extract_mask(big), "top", "1", strict=False)
    assert "cut_off" in [i.code for i in issues]
    assert any("cut off" in i.message and "camera 'top'" in i.message for i in issues)
    # a lighting change: the background image no longer matches the scene
    darker = (empty.astype(np.float64) * 0.55).astype(np.uint8)
    m = sil.extract_mask(img, sil.SilhouetteConfig(method="background"), background=darker)
    with pytest.raises(SilhouetteError, match="covers .* of the image.*lighting change"):
        sil.validate_mask(m, "front", "000001")


def test_extract_masks_on_invalid_modes():
    img, truth, empty = render_frame(8)
    stack = np.stack([img, empty])
    with pytest.raises(SilhouetteError, match="camera 'b', frame 'x': empty"):
        sil.extract_masks(stack, camera_names=["a", "b"], frame="x")
    with pytest.warns(UserWarning, match="camera 'b'.*empty"):
        out = sil.extract_masks(stack, sil.SilhouetteConfig(on_invalid="warn"), camera_names=["a", "b"], frame="x")
    assert iou(out[0], truth) >= 0.97 and not out[1].any()


def test_config_is_frozen_and_checked():
    cfg = sil.SilhouetteConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sat_min = 3
    with pytest.raises(SilhouetteError, match="method"):
        sil.SilhouetteConfig(method="green")
    with pytest.raises(SilhouetteError, match="open_px"):
        sil.SilhouetteConfig(open_px=-1)
    with pytest.raises(SilhouetteError, match="RGB uint8"):
        sil.chroma_key_mask(np.zeros((4, 4), np.uint8))


# ------------------------------------------------------------------ footage


def frames_for(n, n_cams=2, seed=10):
    out = []
    for i in range(n):
        per = [render_frame(seed + 7 * i + c, ss=2) for c in range(n_cams)]
        out.append(per)
    return out


def test_image_folders_and_capture_masks(tmp_path):
    data = frames_for(2)
    for c, name in enumerate(("a", "b")):
        for i, per in enumerate(data):
            ext = ".png" if c == 0 else ".jpg"
            io.write_image_atomic(tmp_path / name / f"{i:03d}{ext}", per[c][0])
    fo = sil.open_footage({"a": tmp_path / "a", "b": tmp_path / "b"})
    assert len(fo) == 2 and fo.frame_names == ["000", "001"]
    for (name, imgs), per in zip(fo, data):
        m = sil.extract_masks(imgs, camera_names=fo.camera_names, frame=name)
        assert iou(m[0], per[0][1]) >= 0.97 and iou(m[1], per[1][1]) >= 0.96  # b is JPEG
    np.testing.assert_array_equal(fo.read(1)[0], data[1][0][0])
    io.write_image_atomic(tmp_path / "b" / "002.jpg", data[0][1][0])
    with pytest.raises(SilhouetteError, match="different numbers of frames.*'a': 2, 'b': 3"):
        sil.open_footage({"a": tmp_path / "a", "b": tmp_path / "b"})
    # a colour capture: Capture.masks runs this module
    from jaxhand.camera import make_camera

    cams = [make_camera([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], np.eye(3), [0, 0, 600], name=n)
            for n in ("a", "b")]
    io.write_capture(tmp_path / "cap", cams, {f"{i}": np.stack([p[0] for p in per]) for i, per in enumerate(data)},
                     backgrounds=np.stack([p[2] for p in data[0]]))
    cap = io.read_capture(tmp_path / "cap")
    assert cap.is_color and cap.has_background
    m = cap.masks("1")
    assert m.shape == (2, H, W) and iou(m[0], data[1][0][1]) >= 0.97
    m = cap.masks("1", sil.SilhouetteConfig(method="both"))
    assert iou(m[1], data[1][1][1]) >= 0.97


def _write_video(path, frames):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10, (W, H))
    assert vw.isOpened()
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()


def test_videos_aligned_by_index(tmp_path):
    data = frames_for(3)
    _write_video(tmp_path / "a.avi", [per[0][0] for per in data])
    _write_video(tmp_path / "b.avi", [per[1][0] for per in data])
    fo = sil.open_footage({"a": tmp_path / "a.avi", "b": tmp_path / "b.avi"})
    assert fo.frame_names == ["000000", "000001", "000002"]
    got = list(fo)
    assert len(got) == 3
    for (_, imgs), per in zip(got, data):
        m = sil.extract_masks(imgs)
        assert iou(m[0], per[0][1]) >= 0.97 and iou(m[1], per[1][1]) >= 0.97
    _write_video(tmp_path / "c.avi", [per[1][0] for per in data[:2]])
    with pytest.raises(SilhouetteError, match="different numbers of frames.*'a': 3, 'c': 2"):
        sil.open_footage({"a": tmp_path / "a.avi", "c": tmp_path / "c.avi"})
    with pytest.raises(JaxhandError, match="not found"):
        sil.open_footage({"a": tmp_path / "nope.avi"})
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(SilhouetteError, match="neither an image folder nor a video"):
        sil.open_footage({"a": tmp_path / "x.txt"})


# ------------------------------------------------------------------ the simulated hand


def _as_rgb(frames):
    """jaxhand.silhouette takes RGB. jaxhand.sim.render_color has returned BGR (OpenCV's
    order); the board is blue, so its channel order is read off an image corner."""
    corner = frames[:, :8, :8].reshape(-1, 3).mean(0)
    return frames[..., ::-1] if corner[0] > corner[2] else frames


@pytest.mark.parametrize("pose", ["paper-mp10", "fist"])
def test_simulated_hand_iou(pose, cams4):
    sim = pytest.importorskip("jaxhand.sim")
    model = sim.default_hand()
    p = sim.named_pose(pose)
    frames = _as_rgb(sim.render_color(model, p, cams4, gradient=0.5, noise=5.0, seed=1))
    truth = sim.render_silhouettes(model, p, cams4)
    masks = sil.extract_masks(frames, camera_names=[c.name for c in cams4], frame=pose)
    for c, m, t in zip(cams4, masks, truth):
        assert iou(m, t) >= 0.97, (pose, c.name, iou(m, t))
