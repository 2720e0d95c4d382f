"""Per-user hand shape: profiles (files, errors, the template deformation with its knuckle
and thumb-base parameters) and shape calibration on simulated hands of other proportions
(0.85x, 1.15x, a longer middle finger) and on a foreign procedural hand, then pose fits on
those hands with the calibrated model against the default one."""

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhand import ConfigError, FitError
from jaxhand.fit import FitSettings, fit_frame, pose_errors
from jaxhand.fit.shape import ShapeSettings, calibrate_shape, describe
from jaxhand.hand import HandShape, build_hand, default_hand, fingertips, skin
from jaxhand.hand.profile import (LENGTH_BONES, PROFILE_FORMAT, HandProfile, ShapeParams, hand_dims,
                                  load_profile, profile_from_model, reshape, save_profile, template_lengths)
from jaxhand.sim import base_pose, named_pose, render_silhouettes

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import procedural_hands as PH  # noqa: E402

# The pose fits share test_fit's compile: level 8, default settings.
LEVEL = 8
#: Recovered lengths (each digit, the palm, the whole hand) within this fraction.
LENGTH_TOL = 0.025


def _long_middle(f=1.12):
    s = HandShape()
    seg = list(s.seg_len)
    seg[1] = tuple(f * x for x in seg[1])
    return build_hand(dataclasses.replace(s, seg_len=tuple(seg)))


HANDS = {"small": lambda: default_hand(scale=0.85), "large": lambda: default_hand(scale=1.15),
         "long_middle": _long_middle}
TRUE_SCALE = {"small": 0.85, "large": 1.15, "long_middle": 1.0}


# --------------------------------------------------------------------------- profiles


def test_identity_profile_is_the_default_hand(hand):
    m = HandProfile().model()
    np.testing.assert_allclose(np.asarray(m.verts), np.asarray(hand.verts), atol=1e-4)
    np.testing.assert_allclose(np.asarray(m.bone_origin), np.asarray(hand.bone_origin), atol=1e-4)
    # same topology and static fields: the fits compiled for the default hand serve it
    assert jax.tree_util.tree_structure(m) == jax.tree_util.tree_structure(hand)
    assert np.array_equal(m.faces, hand.faces)


def test_profile_of_a_built_hand_matches_it():
    """Deforming the template to a built hand's bone lengths reproduces its joints and
    lengths, and its surface to within the meshes' ring spacing."""
    for name in ("large", "long_middle"):
        true = HANDS[name]()
        m = profile_from_model(true).model()
        np.testing.assert_allclose(template_lengths(m), template_lengths(true), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(m.bone_origin), np.asarray(true.bone_origin), atol=1e-3)
        from scipy.spatial import cKDTree
        d, _ = cKDTree(np.asarray(true.verts)).query(np.asarray(m.verts))
        assert d.mean() < 0.2 and d.max() < 3.0, (name, d.mean(), d.max())


def test_reshape_is_differentiable(hand):
    """d skin / d shape through the deformation: autodiff against central differences, for
    the factors, a knuckle offset, the thumb base's offset and each of the thumb's axes."""
    p0 = jnp.asarray(named_pose("pinch"))
    # a weight with a mean: the offsets translate their vertices
    c = jnp.asarray(np.random.default_rng(0).normal(size=(hand.n_verts, 3)) + 1.0, jnp.float32)

    def tip_x(q):
        prm = ShapeParams(q[0], q[1], jnp.zeros(19).at[LENGTH_BONES.index("index_prox")].set(q[2]),
                          knuckle=jnp.zeros((4, 2)).at[2].set(q[3:5]), thumb_base=q[5:8], thumb_axes=q[8:11])
        return jnp.sum(skin(reshape(hand, prm), p0) * c)

    q = jnp.array([0.05, -0.03, 0.1, 2.0, -1.5, 1.0, 0.5, -2.0, 0.05, -0.04, 0.08])
    g = np.asarray(jax.jit(jax.grad(tip_x))(q))
    f = jax.jit(tip_x)
    step = np.r_[1e-2, 1e-2, 1e-2, np.full(5, 0.2), np.full(3, 1e-2)]
    for k in range(len(q)):
        e = jnp.zeros(len(q)).at[k].set(step[k])
        fd = (float(f(q + e)) - float(f(q - e))) / (2 * step[k])
        assert abs(fd - g[k]) <= 1e-2 * abs(g[k]) + 1.0, (k, fd, g[k])
    assert np.abs(g).min() > 10.0  # each parameter moves the surface


def test_reshape_moves_a_knuckle_by_its_offset(hand):
    """A knuckle offset carries its MP joint, the finger beyond it and that finger's
    surface by the offset; the metacarpal's base, the other fingers and the wrist stay."""
    k = ShapeParams.zeros()
    m = reshape(hand, ShapeParams(k.log_scale, k.log_width, k.log_length,
                                  knuckle=jnp.zeros((4, 2)).at[2].set(jnp.array([3.0, -4.0]))))
    d = np.asarray(m.bone_origin - hand.bone_origin)
    bi = {n: i for i, n in enumerate(hand.bone_names)}
    for b in ("ring_prox", "ring_mid", "ring_dist"):
        np.testing.assert_allclose(d[bi[b]], [3.0, -4.0, 0.0], atol=1e-4)
    for b in ("ring_meta", "middle_prox", "little_prox", "thumb_cm", "palm"):
        np.testing.assert_allclose(d[bi[b]], 0.0, atol=1e-4)
    dv = np.asarray(m.verts - hand.verts)
    w = np.asarray(hand.weights)
    own = w[:, [bi["ring_prox"], bi["ring_mid"], bi["ring_dist"]]].sum(1) > 0.999
    np.testing.assert_allclose(dv[own], np.broadcast_to([3.0, -4.0, 0.0], dv[own].shape), atol=1e-3)
    assert np.abs(dv[hand.part == 0][np.asarray(hand.verts)[hand.part == 0, 0] < 20.0]).max() < 1e-4
    # the fingertip moves with it (pose 0: world = hand frame)
    z = jnp.zeros(31)
    np.testing.assert_allclose(np.asarray(fingertips(m, z) - fingertips(hand, z)),
                               np.array([[0, 0, 0]] * 3 + [[3.0, -4.0, 0.0], [0, 0, 0]]), atol=1e-4)


def test_thumb_axes_turn_the_thumb_as_a_built_hand(hand):
    """The thumb's base axes: offsets of spread, tilt and roll give the joints and axes of
    a hand built with those angles (the thumb's CM DOFs turn about the new axes); the
    thumb base's offset carries the thumb chain."""
    k = ShapeParams.zeros()
    m = reshape(hand, ShapeParams(k.log_scale, k.log_width, k.log_length,
                                  thumb_axes=jnp.radians(jnp.array([5.0, -4.0, 8.0]))))
    s = HandShape()
    built = build_hand(dataclasses.replace(s, thumb_spread_deg=s.thumb_spread_deg + 5.0,
                                           thumb_dip_deg=s.thumb_dip_deg - 4.0, thumb_roll_deg=s.thumb_roll_deg + 8.0))
    np.testing.assert_allclose(np.asarray(m.bone_origin), np.asarray(built.bone_origin), atol=1e-4)
    np.testing.assert_allclose(np.asarray(m.bone_frame), np.asarray(built.bone_frame), atol=1e-5)
    pose = named_pose("pinch")
    np.testing.assert_allclose(np.asarray(fingertips(m, pose)), np.asarray(fingertips(built, pose)), atol=1e-3)
    m2 = reshape(hand, ShapeParams(k.log_scale, k.log_width, k.log_length, thumb_base=jnp.array([1.0, -2.0, 3.0])))
    d = np.asarray(m2.bone_origin - hand.bone_origin)
    thumb = [i for i, n in enumerate(hand.bone_names) if n.startswith("thumb")]
    np.testing.assert_allclose(d[thumb], np.broadcast_to([1.0, -2.0, 3.0], (len(thumb), 3)), atol=1e-4)
    assert np.abs(np.delete(d, thumb, axis=0)).max() < 1e-4


def test_profile_file_round_trip(tmp_path):
    true = HANDS["long_middle"]()
    p = profile_from_model(true)
    path = save_profile(tmp_path / "hand.json", p)
    doc = json.loads(path.read_text())
    assert set(doc["lengths_mm"]) == set(LENGTH_BONES)
    assert doc["summary_mm"]["digit"]["middle"] == pytest.approx(hand_dims(true)["digit"]["middle"], abs=0.01)
    q = load_profile(path)
    np.testing.assert_allclose(q.lengths(), p.lengths(), atol=1e-3)
    # a partial profile: the unnamed bones are scale x the template's
    (tmp_path / "part.json").write_text(json.dumps({"scale": 1.1, "lengths_mm": {"index_prox": 50.0}}))
    r = load_profile(tmp_path / "part.json")
    L = r.lengths()
    assert L[LENGTH_BONES.index("index_prox")] == 50.0
    assert L[LENGTH_BONES.index("ring_prox")] == pytest.approx(1.1 * 42.0, rel=1e-6)


def test_profile_file_round_trip_of_the_knuckles_and_thumb(tmp_path):
    """Format 2: the knuckle offsets, the thumb base's and the thumb's axes go through the
    file under readable keys and give the same model."""
    p = HandProfile(scale=1.05, palm_width=0.97, knuckles_mm=((1.5, 2.0), (0.0, -1.0), (-2.5, -3.0), (4.0, -6.5)),
                    thumb_base_mm=(2.0, -1.0, 3.5), thumb_axes_deg=(6.0, -3.0, 10.0))
    path = save_profile(tmp_path / "hand.json", p)
    doc = json.loads(path.read_text())
    assert doc["format"] == PROFILE_FORMAT == "jaxhand-hand-profile/2"
    assert doc["knuckles_mm"]["little"] == [4.0, -6.5] and doc["thumb_base_mm"] == [2.0, -1.0, 3.5]
    assert doc["thumb_axes_deg"] == {"spread": 6.0, "tilt": -3.0, "roll": 10.0}
    q = load_profile(path)
    np.testing.assert_allclose(q.knuckles(), p.knuckles())
    np.testing.assert_allclose(q.thumb_base(), p.thumb_base())
    np.testing.assert_allclose(q.thumb_axes(), p.thumb_axes())
    np.testing.assert_allclose(np.asarray(q.model().verts), np.asarray(p.model().verts), atol=1e-3)
    np.testing.assert_allclose(doc["summary_mm"]["knuckles"]["little"], p.knuckle_positions()[3], atol=1e-3)
    # from the parameters and back
    r = HandProfile.from_params(p.params())
    np.testing.assert_allclose(r.knuckles(), p.knuckles(), atol=1e-5)
    np.testing.assert_allclose(r.thumb_axes(), p.thumb_axes(), atol=1e-4)


def test_version1_profile_still_loads(tmp_path):
    """A version-1 file (lengths only) loads with zero offsets and gives the model it gave;
    the version-2 keys are not part of format 1."""
    true = HANDS["long_middle"]()
    doc = {"format": "jaxhand-hand-profile/1", "side": "right", "scale": 1.0, "palm_width": 1.02,
           "lengths_mm": {n: float(x) for n, x in zip(LENGTH_BONES, template_lengths(true))},
           "summary_mm": {"hand_length": 200.0}, "calibration": {"frames": 1}}
    (tmp_path / "v1.json").write_text(json.dumps(doc))
    p = load_profile(tmp_path / "v1.json")
    assert not np.any(p.knuckles()) and not np.any(p.thumb_base()) and not np.any(p.thumb_axes())
    np.testing.assert_allclose(template_lengths(p.model()), template_lengths(true), rtol=1e-5)
    (tmp_path / "v1b.json").write_text(json.dumps({**doc, "knuckles_mm": {"ring": [1.0, 0.0]}}))
    with pytest.raises(ConfigError, match="unknown key.*format 'jaxhand-hand-profile/1'"):
        load_profile(tmp_path / "v1b.json")


@pytest.mark.parametrize("doc, match", [
    (None, "not found"),
    ("{not json", "invalid JSON"),
    ({"scale": 1.0, "sclae": 2}, "unknown key"),
    ({"lengths_mm": {"index_proximal": 40.0}}, "unknown bone"),
    ({"scale": float("nan")}, "finite"),
    ({"lengths_mm": {"index_prox": "long"}}, "finite number"),
    ({"lengths_mm": {"index_prox": 400.0}}, "not plausible"),
    ({"side": "both"}, "side"),
    ({"format": "other/2"}, "format"),
    ({"knuckles_mm": {"thumb": [1.0, 0.0]}}, "unknown name"),
    ({"knuckles_mm": {"ring": [1.0]}}, r"\[dx, dy\]"),
    ({"knuckles_mm": {"ring": [45.0, 0.0]}}, "not plausible"),
    ({"knuckles_mm": {"ring": [0.0, 16.0]}}, "apart"),
    ({"thumb_base_mm": [1.0, 2.0]}, r"\[dx, dy, dz\]"),
    ({"thumb_axes_deg": {"yaw": 3.0}}, "unknown name"),
    ({"thumb_axes_deg": {"roll": float("inf")}}, "finite"),
    ({"thumb_axes_deg": {"roll": 80.0}}, "not plausible"),
])
def test_bad_profiles(tmp_path, doc, match):
    path = tmp_path / "p.json"
    if isinstance(doc, dict):
        path.write_text(json.dumps(doc))
    elif isinstance(doc, str):
        path.write_text(doc)
    with pytest.raises(ConfigError, match=match):
        load_profile(path)


def test_fit_cli_bad_hand_profile(tmp_path, capsys):
    from jaxhand.fit.__main__ import main
    (tmp_path / "bad.json").write_text(json.dumps({"scale": 1.0, "palm": 2}))
    assert main(["--hand", str(tmp_path / "bad.json"), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key" in capsys.readouterr().err
    assert main(["--hand", str(tmp_path / "none.json"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_calibrate_shape_bad_input(cams4):
    m = render_silhouettes(default_hand(), base_pose(), cams4)
    with pytest.raises(FitError, match="init_poses"):
        calibrate_shape([m], cams4, np.zeros((2, 31)))
    with pytest.raises(FitError, match="NaN"):
        calibrate_shape([m], cams4, np.full(31, np.nan))
    with pytest.raises(FitError, match="empty"):
        calibrate_shape([np.zeros_like(m)], cams4, base_pose())
    with pytest.raises(FitError, match="segments"):
        ShapeSettings(segments="finger")


# --------------------------------------------------------------------------- calibration


@pytest.fixture(scope="module")
def calibrated(cams4):
    """Each simulated hand calibrated from one frame of the open hand (wrist free), from
    the given start without the multi-start pose refit (the scene's base is this hand's;
    the refit is tested on the foreign hand below)."""
    out = {}
    for name, make in HANDS.items():
        true = make()
        masks = render_silhouettes(true, named_pose("flat"), cams4)
        out[name] = (true, calibrate_shape([masks], cams4, base_pose(), settings=ShapeSettings(refit=False),
                                           fit_settings=FitSettings(level=LEVEL)))
    return out


@pytest.mark.parametrize("name", list(HANDS))
def test_calibration_recovers_lengths(calibrated, name):
    true, res = calibrated[name]
    t, r = hand_dims(true), res.dims
    rel = {f"digit {k}": r["digit"][k] / t["digit"][k] - 1 for k in t["digit"]}
    rel["palm"] = r["palm_length"] / t["palm_length"] - 1
    rel["hand"] = r["hand_length"] / t["hand_length"] - 1
    bad = {k: round(100 * v, 2) for k, v in rel.items() if abs(v) > LENGTH_TOL}
    assert not bad, f"{name}: off by more than {100 * LENGTH_TOL}% (in %): {bad}"
    # the widths (the global scale) are looser: the silhouettes see a finger's breadth
    # across a few pixels only
    assert abs(res.profile.scale / TRUE_SCALE[name] - 1) < 0.06, res.profile.scale
    assert float(np.min(res.inside)) > 0.98
    assert len(describe(res)) >= 4


def test_calibration_sees_the_long_middle_finger(calibrated):
    """The middle finger's length relative to its neighbours, not just the hand's size."""
    true, res = calibrated["long_middle"]
    ratio = lambda d: d["digit"]["middle"] / (0.5 * (d["digit"]["index"] + d["digit"]["ring"]))  # noqa: E731
    assert ratio(hand_dims(true)) > 1.08 * ratio(hand_dims(default_hand()))  # the test can fail
    assert ratio(res.dims) == pytest.approx(ratio(hand_dims(true)), rel=0.02)


def test_calibration_of_a_foreign_hand(cams4):
    """A procedural hand (benchmarks/procedural_hands.py: its own proportions, knuckle
    positions, surface and kinematics; a left hand) calibrated from one open-hand frame,
    wrist free: every digit length (fingers MP to tip, thumb CM to tip) within 5 %, the
    fingertips of the calibration frame within a few mm of the hand's own. This hand is one
    of those whose open frame shows its lengths: across the population an open hand hides
    where the MP joints lie along the fingers (docs/hand_shape.md has the figures)."""
    h = PH.ProceduralHand(PH.sample_shape(1, "left"))
    pose = base_pose()
    res = calibrate_shape([h.masks(pose, cams4)], cams4, pose, side="left", fit_settings=FitSettings(level=LEVEL))
    truth = h.true_lengths()
    rel = {d: round(100 * (res.dims["digit"][d] / truth[d] - 1), 2) for d in truth}
    assert all(abs(v) <= 5.0 for v in rel.values()), rel
    tips = np.linalg.norm(np.asarray(fingertips(res.model, res.poses[0])) - h.fingertips(pose), axis=1)
    assert tips.mean() < 3.0 and tips.max() < 5.0, tips
    assert res.profile.side == "left" and res.model.side == "left"
    assert res.profile.knuckles_mm is not None and float(res.inside[0]) > 0.9


_POSES = ("paper-mp30", "pinch")


def _fit_errors(model, true, cams, per_tip=False):
    errs, tips, per = [], [], []
    for name in _POSES:
        truth = named_pose(name)
        masks = render_silhouettes(true, truth, cams)
        res, _ = fit_frame(masks, cams, base_pose(), FitSettings(method="lm", level=LEVEL), model=model)
        assert res.ok
        errs.append(float(pose_errors(np.asarray(res.pose), truth)["mean_deg"]))
        got = np.asarray(fingertips(model, res.pose))
        want = np.asarray(fingertips(true, jnp.asarray(truth)))
        tips.append(float(np.linalg.norm(got - want, axis=1).mean()))
        per.append(np.linalg.norm(got - want, axis=1))
    if per_tip:
        return np.mean(errs), np.mean(tips), np.mean(per, axis=0)
    return np.mean(errs), np.mean(tips)


@pytest.fixture(scope="module")
def default_hand_errors(hand, cams4):
    return _fit_errors(hand, hand, cams4)


@pytest.mark.parametrize("name", list(HANDS))
def test_pose_error_with_the_calibrated_hand(calibrated, default_hand_errors, hand, cams4, name):
    """On each simulated hand, fits with its calibrated model are as accurate as fits of
    the default hand with the default model; the default model on that hand is worse."""
    true, res = calibrated[name]
    ref_deg, ref_tip = default_hand_errors
    cal_deg, cal_tip, cal_per = _fit_errors(res.model, true, cams4, per_tip=True)
    def_deg, def_tip, def_per = _fit_errors(hand, true, cams4, per_tip=True)
    assert cal_deg <= ref_deg + 0.75, (cal_deg, ref_deg)
    assert cal_tip <= ref_tip + 2.0, (cal_tip, ref_tip)
    # The control: the default model on this hand is clearly worse.
    if name == "long_middle":
        # One finger 12 % longer shows at its own fingertip; the fitter bends the default
        # model's joints toward it, so its joint angles are only a little worse (measured
        # 2.0 against 1.7 deg) and the five-tip mean moves by ~2 mm.
        assert def_per[2] >= cal_per[2] + 6.0, (def_per, cal_per)
    else:
        assert def_deg >= cal_deg + 1.5, (def_deg, cal_deg)
        assert def_tip >= cal_tip + 3.0, (def_tip, cal_tip)


def test_cli_calibrate_then_fit_with_the_profile(tmp_path, calibrated, capsys):
    """``--calibrate-shape`` writes a profile of the capture's hand; ``--hand`` fits with it."""
    from jaxhand.fit.__main__ import main
    from jaxhand.io import pose_to_dict, write_json_atomic
    from jaxhand.sim import simulate_capture

    true = calibrated["large"][0]
    cap = simulate_capture(tmp_path / "big", pose="flat", model=true)
    write_json_atomic(tmp_path / "init.json", {"pose": pose_to_dict(base_pose())})
    assert main(["--capture", str(cap), "--init", str(tmp_path / "init.json"), "--free-wrist", "--level", str(LEVEL),
                 "--calibrate-shape", "--out", str(tmp_path / "cal")]) == 0
    printed = capsys.readouterr().out
    assert "hand length" in printed and "hand_profile.json" in printed
    prof = load_profile(tmp_path / "cal" / "hand_profile.json")
    assert prof.model().n_verts == default_hand().n_verts
    assert hand_dims(prof.model())["hand_length"] == pytest.approx(hand_dims(true)["hand_length"], rel=LENGTH_TOL)
    cap2 = simulate_capture(tmp_path / "big2", pose="paper-mp30", model=true)
    assert main(["--capture", str(cap2), "--init", str(tmp_path / "init.json"), "--level", str(LEVEL), "--quiet",
                 "--hand", str(tmp_path / "cal" / "hand_profile.json"), "--out", str(tmp_path / "fit")]) == 0
    doc = json.loads((tmp_path / "fit" / "000000.json").read_text())
    assert doc["errors"]["mean_deg"] < 3.0


def test_cli_calibrate_a_capture_without_a_start(tmp_path, calibrated, capsys):
    """``--calibrate-shape`` on a capture without ``--init``: the frame is fitted first
    (base and side found, the fit restarted where not good), the shape is solved from
    that fit, and the profile has the hand's length."""
    from jaxhand.fit.__main__ import main
    from jaxhand.sim import simulate_capture

    true = calibrated["large"][0]
    cap = simulate_capture(tmp_path / "big", pose="flat", model=true)
    assert main(["--capture", str(cap), "--level", str(LEVEL), "--calibrate-shape", "--quiet",
                 "--out", str(tmp_path / "cal")]) == 0
    prof = load_profile(tmp_path / "cal" / "hand_profile.json")
    assert prof.side == "right"
    assert hand_dims(prof.model())["hand_length"] == pytest.approx(hand_dims(true)["hand_length"], rel=LENGTH_TOL)


def test_calibrate_from_starts_keeps_the_better_explaining_start(cams4, monkeypatch):
    """Of several start sets the calibration keeps the one whose poses explain the masks
    better (a start set seen before is not solved again); when every calibration fails,
    the error is raised. The shape solve itself is stood in for by one that keeps its
    start poses, so that what is tested is the choice."""
    import types
    import jaxhand.fit.shape as S
    hand = default_hand()
    p = named_pose("paper-mp10")
    masks = [np.asarray(render_silhouettes(hand, p, cams4))]
    wrong = np.array(p)
    wrong[6:] = np.asarray(hand.upper)[6:]  # every finger curled: explains the open hand badly
    calls = []

    def solve(masks_list, cameras, P, side, **kw):
        calls.append(side)
        return types.SimpleNamespace(model=hand, poses=np.asarray(P), side=side)

    monkeypatch.setattr(S, "calibrate_shape", solve)
    got = S.calibrate_from_starts(masks, cams4, [("right", wrong[None]), ("right", np.array(p)[None]),
                                                 ("right", wrong[None])])
    assert np.allclose(got.poses[0], p) and calls == ["right", "right"]

    def fails(*a, **kw):
        raise FitError("calibrate_shape: the estimated shape is not plausible")

    monkeypatch.setattr(S, "calibrate_shape", fails)
    with pytest.raises(FitError, match="not plausible"):
        S.calibrate_from_starts(masks, cams4, [("right", np.array(p)[None])])


def test_unknown_base_starts_locate_each_frame_once(cams4, monkeypatch):
    """The calibration's start sets (a frame's fit and its located start) come from one
    ``locate`` a frame: the fit starts from the same candidates, and its pose equals that
    of a plain ``fit_frame``, which locates by itself."""
    import jaxhand.fit.api as A
    import jaxhand.fit.shape as S
    p = named_pose("paper-mp10")
    masks = np.asarray(render_silhouettes(default_hand(), p, cams4))
    fs = FitSettings(level=6)
    plain, _ = fit_frame(masks, cams4, None, fs)
    calls = []
    real = S.locate

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(S, "locate", counted)
    monkeypatch.setattr(A, "locate", counted)
    (side, fits), (side2, found) = S.unknown_base_starts([masks], cams4, fs)
    assert len(calls) == 1 and side == side2 == "right" and fits.shape == found.shape == (1, 31)
    assert np.allclose(fits[0], np.asarray(plain.pose), atol=1e-5)
