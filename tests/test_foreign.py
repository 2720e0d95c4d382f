"""Hands that are not jaxhand's mesh, and results that say how far they can be trusted:
the quality flag, the side, a start that does not flip, stability to a one-pixel change of
the masks, and a small run of the foreign-hand benchmark (benchmarks/foreign.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import foreign as FB  # noqa: E402
import foreign_cases as FC  # noqa: E402
import procedural_hands as PH  # noqa: E402

from jaxhand.camera import rig  # noqa: E402
from jaxhand.capture import read_capture, write_capture  # noqa: E402
from jaxhand.errors import FitError  # noqa: E402
from jaxhand.fit import FitSettings, LMSettings, fit_frame  # noqa: E402
from jaxhand.fit.settings import QualityThresholds  # noqa: E402
from jaxhand.fit.quality import QUALITY_FLAGS, assess  # noqa: E402
from jaxhand.geometry import matrix_to_rotvec, rotvecs_to_matrices_np  # noqa: E402
from jaxhand.hand import DOF_INDEX, default_hand, fingertips  # noqa: E402
from jaxhand.parallel import threads  # noqa: E402
from jaxhand.sim import base_pose, make_truth, named_pose, render_silhouettes  # noqa: E402


@pytest.fixture(scope="module")
def cams():
    return rig("4view")


def _turned(pose, axis, deg):
    """``pose`` with the wrist turned by ``deg`` about the world ``axis`` through the hand."""
    p = np.array(pose, np.float64)
    R = rotvecs_to_matrices_np(np.asarray(axis, np.float64) * np.radians(deg))
    p[3:6] = matrix_to_rotvec(R @ rotvecs_to_matrices_np(p[3:6]))
    return p.astype(np.float32)


def _tip_error(res, true_tips):
    tips = np.asarray(fingertips(default_hand(res.side), res.pose))
    return np.linalg.norm(tips - true_tips, axis=1)


def test_quality_flags_the_truth_good_and_a_flip_or_mirror_failed(cams):
    """The flag from the silhouettes alone: the true pose is good (IoU 1 at the sampled
    pixels), the hand turned end for end about its long axis or mirrored is failed."""
    hand = default_hand()
    p = named_pose("paper-mp10")
    masks = render_silhouettes(hand, p, cams)
    q = assess(hand, p, masks, cams)
    assert q.flag == "good" and q.iou_mean > 0.99 and len(q.views) == 4
    flipped = assess(hand, _turned(p, [0, 0, 1], 180), masks, cams)
    assert flipped.flag == "failed" and flipped.reasons
    mirrored = assess(default_hand("left"), p, masks, cams)
    assert mirrored.flag == "failed"
    assert assess(hand, np.full(31, np.nan), masks, cams, ok=False).flag == "failed"
    d = q.to_dict()
    assert d["flag"] in QUALITY_FLAGS and set(d["views"]) == {c.name for c in cams}


def test_a_frame_that_another_fit_explains_as_well_is_ambiguous(cams):
    """with_ambiguity: another fit whose mean IoU is within ``ambiguous_iou`` of the chosen
    one's, with the fingertips farther than ``doubtful_ambiguity_mm`` away, makes a good
    frame doubtful; one farther in IoU, or nearer in mm, does not. fit_frame's own pick
    (api._ambiguous) measures the fingertips of each fit with its own side's model: the
    distance computed here from ``fingertips`` directly."""
    import dataclasses
    from jaxhand.fit import api
    from jaxhand.fit.quality import with_ambiguity
    from jaxhand.fit.result import FitResult
    hand = default_hand()
    p = named_pose("paper-mp10")
    q = assess(hand, p, render_silhouettes(hand, p, cams), cams)
    tips = np.asarray(fingertips(hand, p), np.float64)
    th = QualityThresholds()
    near = with_ambiguity(q, tips, [(q.iou_mean - 0.001, tips + [8.0, 0.0, 0.0])], th)
    assert near.flag == "doubtful" and near.ambiguity_mm == pytest.approx(8.0)
    assert "ambiguous" in near.reasons[-1] and near.to_dict()["ambiguity_mm"] == 8.0
    far = with_ambiguity(q, tips, [(q.iou_mean - 0.01, tips + [30.0, 0.0, 0.0])], th)
    assert far.flag == "good" and far.ambiguity_mm == 0.0 and far.reasons == q.reasons
    close = with_ambiguity(q, tips, [(q.iou_mean, tips + [3.0, 0.0, 0.0])], th)
    assert close.flag == "good" and close.ambiguity_mm == pytest.approx(3.0)
    failed = dataclasses.replace(q, flag="failed")
    assert with_ambiguity(failed, tips, [(q.iou_mean, tips + 9.0)], th).flag == "failed"
    with pytest.raises(FitError):
        QualityThresholds(doubtful_ambiguity_mm=0.0)

    def result(pose, iou, side):
        z = np.zeros(1, np.float32)
        return FitResult(pose=np.asarray(pose, np.float32), trace_pose=z, trace_cost=z, trace_inside=z, iterations=0,
                         inside_rate=1.0, ok=True, quality=dataclasses.replace(q, iou_mean=iou), side=side)

    curled = np.array(p, np.float32)
    curled[DOF_INDEX["index_pip_flex"]] += np.radians(40.0)
    best = result(p, q.iou_mean, "right")
    pool = [best, result(curled, q.iou_mean - 0.002, "right"), result(p, q.iou_mean - 0.5, "left")]
    out = api._ambiguous(best, pool, [hand, default_hand("left")], FitSettings())
    want = np.linalg.norm(np.asarray(fingertips(hand, curled)) - tips, axis=1).mean()
    assert want > 5.0 and out.quality.ambiguity_mm == pytest.approx(want, abs=1e-3)
    assert out.quality.flag == "doubtful"
    assert api._ambiguous(best, [best], [hand], FitSettings()).quality.ambiguity_mm == 0.0


@pytest.mark.parametrize("pose", ["flat", "spread"])
def test_quality_flags_a_finger_left_out_that_the_fractions_pass(cams, pose):
    """A fit with the little finger curled into the palm where the masks show it straight
    covers nearly all of every mask (the fractions and the IoU pass it as good), but the
    finger's silhouette is left unexplained over more than 22 mm in two views: doubtful,
    with the depth in the reason. Beside its neighbour (``flat``) too: the depth is
    followed inside the mask, so it is the finger's length, not the ~15 mm to the ring
    finger across the gap. The truth stays good, and so does a forearm in the masks that
    runs on beyond the model's stub (nearer the stub than the hand: not the hand's
    business)."""
    hand = default_hand()
    p = named_pose(pose)
    masks = render_silhouettes(hand, p, cams, forearm=420.0)
    truth = assess(hand, p, masks, cams)
    assert truth.flag == "good" and max(v.unexplained_mm for v in truth.views) < 5.0
    curled = np.array(p)
    for j, deg in (("mp_flex", 90), ("pip_flex", 90), ("dip_flex", 60)):
        curled[DOF_INDEX[f"little_{j}"]] = np.radians(deg)
    lenient = QualityThresholds(doubtful_unexplained_mm=1e6)
    assert assess(hand, curled, masks, cams, thresholds=lenient).flag == "good"  # what the fractions say
    q = assess(hand, curled, masks, cams)
    deep = sorted(v.unexplained_mm for v in q.views)
    assert q.flag == "doubtful" and deep[-2] > 22.0 and any("mm deep unexplained" in r for r in q.reasons)
    assert q.to_dict()["unexplained_mm_max"] == round(deep[-1], 1)
    with pytest.raises(FitError):
        QualityThresholds(doubtful_unexplained_mm=0.0)


def test_unexplained_depth_is_followed_inside_the_mask():
    """``_unexplained_mm`` on drawn shapes, against their lengths: two fingers 2 px apart
    joined at a base, the model covering the base and one finger. The other finger is
    unexplained as deep as it is long (within the octagonal distance's 8 % and a pixel;
    capped at ``UNEXPLAINED_CAP_MM``), though its straight distance to the covered one is
    3 px; a forearm strip beyond the stub does not count; a rim one pixel wide is
    shallow."""
    from jaxhand.fit.quality import UNEXPLAINED_CAP_MM, UNEXPLAINED_RANK, _unexplained_mm

    mask = np.zeros((120, 80), bool)
    mask[90:110, 10:60] = True  # the base
    mask[20:90, 10:20] = True  # finger A
    mask[30:90, 22:32] = True  # finger B: 60 px long, 2 px beside A
    hand = np.zeros_like(mask)
    hand[90:110, 10:60] = True
    hand[20:90, 10:20] = True
    none = np.zeros_like(mask)
    depth = _unexplained_mm(mask, hand, none, 0.5)  # 60 px of 0.5 mm
    assert 30 / 1.08 - 0.5 <= depth <= 30 + 0.5
    assert _unexplained_mm(mask, hand, none, 1.0) == UNEXPLAINED_CAP_MM  # 60 mm: capped
    assert _unexplained_mm(mask, hand | mask, none, 1.0) == 0.0
    rim = mask.copy()
    rim[110, 10:60] = True  # one pixel row below the base
    assert _unexplained_mm(rim, hand | mask, none, 1.0) <= 1.0 + 1e-6
    arm = (hand | mask).copy()
    arm[110:120, 25:45] = True  # the forearm's mask beyond the end of the stub
    stub = np.zeros_like(mask)
    stub[110:113, 25:45] = True
    assert _unexplained_mm(arm, hand | mask, stub, 1.0) == 0.0
    assert UNEXPLAINED_RANK >= 2


def test_side_left_fits_a_left_hand(cams, tmp_path):
    """``--side left`` on a capture of a left hand (base unknown): the result is a left
    hand at the true fingertips, flagged good, in every result file."""
    from jaxhand.fit.__main__ import main
    left = default_hand("left")
    p = named_pose("pinch")
    write_capture(tmp_path / "cap", cams, {"000000": render_silhouettes(left, p, cams)}, truth=make_truth(left, p))
    assert main(["--capture", str(tmp_path / "cap"), "--side", "left", "--out", str(tmp_path / "out"), "--quiet"]) == 0
    doc = json.loads((tmp_path / "out" / "000000.json").read_text())
    assert doc["side"] == "left" and doc["quality"]["flag"] == "good"
    tips = np.array([doc["fingertips_mm"][n] for n in ("thumb", "index", "middle", "ring", "little")])
    truth = np.asarray(fingertips(left, jnp.asarray(p)))
    assert np.linalg.norm(tips - truth, axis=1).mean() < 4.0
    # The error the result reports is against the truth's own fingertips.
    assert doc["errors"]["fingertips_against"] == "truth fingertips"
    assert abs(doc["errors"]["fingertips_mm"] - np.linalg.norm(tips - truth, axis=1).mean()) < 0.01


def test_a_flipped_start_is_recovered_or_flagged(cams):
    """A start turned end for end (and one mirrored about the long axis): with the wrist
    free the fit either recovers the hand or says it failed -- never a wrong pose
    reported good."""
    hand = default_hand()
    p = named_pose("paper-mp30")
    masks = render_silhouettes(hand, p, cams)
    true_tips = np.asarray(fingertips(hand, jnp.asarray(p)))
    fs = FitSettings(lm=LMSettings(freeze_wrist=False))
    for start in (_turned(base_pose(), [1, 0, 0], 180), _turned(base_pose(), [0, 0, 1], 180)):
        res, _ = fit_frame(masks, cams, start, fs, model=hand)
        err = _tip_error(res, true_tips).mean()
        assert (res.quality.flag == "good" and err < 10.0) or res.quality.flag == "failed", (res.quality, err)
        assert res.quality.flag != "good" or err < 10.0
    # Without a start, the global initialisation finds the hand; its starts and the fits
    # from them run side by side on two threads, and give what one thread gives, bit for bit.
    with threads(2):
        res, _ = fit_frame(masks, cams, None, FitSettings(side="right"), model=hand)
    assert res.quality.flag == "good" and _tip_error(res, true_tips).mean() < 4.0
    with threads(1):
        one, _ = fit_frame(masks, cams, None, FitSettings(side="right"), model=hand)
    assert np.array_equal(np.asarray(one.pose), np.asarray(res.pose)) and one.quality == res.quality


def test_one_pixel_erosion_moves_the_fingertips_little(cams):
    """A procedural foreign hand fitted from its masks and from the masks eroded by one
    pixel (base unknown): the fingertips move by at most 3 mm on average."""
    hand = PH.ProceduralHand(PH.sample_shape(0))
    masks = hand.masks(FC.global_pose(FC.pose_of("open", 0), 0), cams)
    eroded = np.stack([cv2.erode(m, np.ones((3, 3), np.uint8)) for m in masks])
    fs = FitSettings(side="right")
    a, _ = fit_frame(masks, cams, None, fs)
    b, _ = fit_frame(eroded, cams, None, fs)
    tips = lambda r: np.asarray(fingertips(default_hand(), r.pose))  # noqa: E731
    assert np.linalg.norm(tips(a) - tips(b), axis=1).mean() <= 3.0


def test_foreign_benchmark_small(tmp_path):
    """The benchmark's machinery on one procedural left hand (two poses): the capture is
    written with the hand's own fingertips, the side is found, the fingertips are near
    the foreign hand's and every frame carries a quality flag."""
    case = FC.Case("procedural1-left", "masks", "4view")
    path = FC.write_case(case, tmp_path, poses=("open", "mp30"))
    cap = read_capture(path)
    assert cap.frames == ["mp30", "open"] and cap.truth_for("open")["fingertips_mm"]
    rows = FB.fit_capture(cap, FitSettings(side="auto"))
    for fr, r in rows.items():
        # Not a flipped or mirrored fit (those are 50-150 mm off): the default model on a
        # foreign hand; the benchmark's own figures are in docs/foreign_hands.md.
        assert r["side"] == "left" and r["flag"] in QUALITY_FLAGS
        assert r["tip_mean"] < 20.0, (fr, r)
    assert abs(rows["mp30"]["index_mp_deg"] - rows["open"]["index_mp_deg"] - 30.0) < 12.0


def test_restart_starts_are_flat_hands_at_and_beside_the_wrist():
    """The restarts: a flat hand at the fit's wrist, and where a shift is given the same
    moved that far along the hand's radial and distal axes (both ways), the wrist turned
    the same."""
    from jaxhand.fit.init import restart_starts
    p = _turned(named_pose("fist"), [0.3, 0.5, 0.8], 70)
    one = restart_starts(p, 0.0)
    assert one.shape == (1, 31) and np.all(one[0, 6:] == 0) and np.allclose(one[0, :6], p[:6])
    five = restart_starts(p, 18.0)
    assert five.shape == (5, 31) and np.all(five[:, 6:] == 0) and np.allclose(five[:, 3:6], p[3:6])
    R = rotvecs_to_matrices_np(p[3:6].astype(np.float64))
    moves = (five[1:, :3] - p[:3]) @ R  # in the hand frame (distal, radial, dorsal)
    np.testing.assert_allclose(moves, [[0, -18, 0], [0, 18, 0], [-18, 0, 0], [18, 0, 0]], atol=1e-3)


def test_a_located_fit_that_is_not_good_is_fitted_again_from_its_own_wrist(cams, monkeypatch):
    """Where the global initialisation's start is poor (here: every finger curled to its
    limit, the wrist 15 mm off), the fit from it is flagged; ``InitSettings.restart`` fits
    again from a flat hand at the fitted wrist and keeps the better fit, which recovers the
    hand. A fit that is good from the start is fitted once more from a flat hand at its own
    wrist (``InitSettings.recheck``), unshifted; with ``recheck`` off, not again."""
    import dataclasses
    import jaxhand.fit.api as api
    hand = default_hand()
    p = named_pose("paper-mp10")
    masks = render_silhouettes(hand, p, cams)
    true_tips = np.asarray(fingertips(hand, jnp.asarray(p)))
    bad = np.array(p, np.float32)
    bad[6:] = np.asarray(hand.upper)[6:]
    bad[0] += 15.0
    monkeypatch.setattr(api, "_located", lambda masks, cameras, settings, hands, times: [(hands[0], bad)])
    calls = []
    restarted = api._restarted
    monkeypatch.setattr(api, "_restarted", lambda best, *a, **k: calls.append((best.quality.flag, k.get("shift_mm")))
                        or restarted(best, *a, **k))
    fs = FitSettings(side="right")
    off = dataclasses.replace(fs, init=dataclasses.replace(fs.init, restart=False))
    res0, _ = fit_frame(masks, cams, None, off, model=hand)
    assert res0.quality.flag != "good" and _tip_error(res0, true_tips).mean() > 20.0 and not calls
    res, _ = fit_frame(masks, cams, None, fs, model=hand)
    assert calls == [(res0.quality.flag, None)]  # the full restart: the settings' shifts
    assert res.quality.flag == "good" and _tip_error(res, true_tips).mean() < 4.0
    monkeypatch.setattr(api, "_located", lambda masks, cameras, settings, hands, times: [(hands[0], p)])
    res2, _ = fit_frame(masks, cams, None, fs, model=hand)
    assert res2.quality.flag == "good" and calls[1:] == [("good", 0.0)]  # good: one recheck, unshifted
    no = dataclasses.replace(fs, init=dataclasses.replace(fs.init, recheck=False))
    res3, _ = fit_frame(masks, cams, None, no, model=hand)
    assert res3.quality.flag == "good" and len(calls) == 2  # no recheck: no second fit
    with pytest.raises(FitError):
        dataclasses.replace(fs.init, recheck="yes")


def test_a_good_located_fit_with_a_finger_curled_is_rechecked(cams):
    """One of jaxhand's own random poses whose located fit curls the middle finger where the
    masks show it straight, at a mean IoU of 0.95 (flagged good, the middle fingertip 48 mm
    off; docs/foreign_hands.md): the recheck from a flat hand at the fitted wrist finds it."""
    from jaxhand.poses import random_poses
    hand = default_hand()
    p = np.asarray(random_poses(8, seed=3))[3]
    masks = render_silhouettes(hand, p, cams)
    res, _ = fit_frame(masks, cams, None, FitSettings(side="right"), model=hand)
    e = _tip_error(res, np.asarray(fingertips(hand, jnp.asarray(p))))
    assert res.quality.flag == "good" and e.max() < 5.0 and e.mean() < 2.0, e


def _with_finger(cams, pose_name, finger, flexion):
    """The default hand's ``pose_name`` seen by ``cams``, and that pose with ``finger``'s
    three flexions set to ``flexion(pose, "mp_flex" | "pip_flex" | "dip_flex")``: ``(hand,
    pose, masks, true fingertips, the changed pose)``."""
    hand = default_hand()
    p = named_pose(pose_name)
    masks = render_silhouettes(hand, p, cams)
    true_tips = np.asarray(fingertips(hand, jnp.asarray(p)))
    bad = np.array(p, np.float32)
    for j in ("mp_flex", "pip_flex", "dip_flex"):
        bad[DOF_INDEX[f"{finger}_{j}"]] = flexion(p, j)
    return hand, p, masks, true_tips, bad


def test_a_curled_finger_fitted_straight_is_fitted_again_curled(cams, monkeypatch):
    """``victory`` (index and middle straight, ring and little curled) fitted with the ring
    finger straight, laid beside the middle one, as its located fit and restarts end
    (docs/foreign_hands.md; stood in for here: every start is that pose): the frame is
    doubtful, so (``InitSettings.curl``, on by default) the fit is also started with each
    straight finger curled (``curled_starts``), which recovers the ring finger. Without
    them it stays wrong and flagged."""
    import dataclasses
    import jaxhand.fit.api as api
    from jaxhand.fit.init import curled_starts
    hand, p, masks, true_tips, bad = _with_finger(cams, "victory", "ring", lambda p, j: 0.0)
    assert len(curled_starts(bad, hand.upper)) == 3 and len(curled_starts(p, hand.upper)) == 2
    monkeypatch.setattr(api, "_located", lambda masks, cameras, settings, hands, times: [(hands[0], bad)])
    monkeypatch.setattr(api, "restart_starts", lambda pose, shift: bad[None])
    fs = FitSettings(side="right")
    off = dataclasses.replace(fs, init=dataclasses.replace(fs.init, curl=False))
    res0, _ = fit_frame(masks, cams, None, off, model=hand)
    assert _tip_error(res0, true_tips)[3] > 30.0 and res0.quality.flag == "doubtful"
    res, _ = fit_frame(masks, cams, None, fs, model=hand)
    e = _tip_error(res, true_tips)
    assert res.quality.flag == "good" and e[3] < 5.0 and e.max() < 6.0, e
    with pytest.raises(FitError):
        dataclasses.replace(fs.init, curl=1)


def test_a_located_frame_fits_both_sides(monkeypatch):
    """``point`` seen by 3 views, side ``auto``: the three best located starts (by IoU
    after their short solves) are all a mirrored left hand; the best right start is kept
    as well, and the fit finds the right hand (docs/foreign_hands.md). Its index, the
    straight finger, within 5 mm."""
    import jaxhand.fit.api as api
    from jaxhand.fit.init import locate
    hand = default_hand()
    cams3 = rig("3view")
    p = named_pose("point")
    masks = render_silhouettes(hand, p, cams3)
    fs = FitSettings(side="auto")
    hands = api.hands_for(fs, hand)
    found = locate(masks, cams3, fs, hands)
    sides = [c.model.side for c in found]
    assert sides[: fs.init.keep] == ["left"] * fs.init.keep and sides[fs.init.keep:] == ["right"], sides
    monkeypatch.setattr(api, "locate", lambda *a: found)  # located once
    res, _ = fit_frame(masks, cams3, None, fs, model=hand)
    e = _tip_error(res, np.asarray(fingertips(hand, jnp.asarray(p))))
    assert res.side == "right" and res.quality.flag == "good" and e[1] < 5.0, (res.side, e)


def test_a_finger_left_out_is_fitted_again_straightened(cams, monkeypatch):
    """A straight index among curled fingers (``point``) fitted with the index curled into
    the palm, as the located start and the flat restart both end on procedural5's
    ``random1`` (stood in for here: both return that start): the index's silhouette is
    left out in several views, so the fit is also started with each curled finger
    straightened (``straightened_starts``), which recovers the hand. Without those starts
    the fit stays wrong and is flagged."""
    import jaxhand.fit.api as api
    from jaxhand.fit.init import straightened_starts
    from jaxhand.fit.quality import deep_views
    hand, p, masks, true_tips, bad = _with_finger(cams, "point", "index",
                                                  lambda p, j: p[DOF_INDEX[f"middle_{j}"]])
    assert len(straightened_starts(bad)) == 4 and len(straightened_starts(p)) == 3
    monkeypatch.setattr(api, "_located", lambda masks, cameras, settings, hands, times: [(hands[0], bad)])
    monkeypatch.setattr(api, "restart_starts", lambda pose, shift: bad[None])
    fs = FitSettings(side="right")
    monkeypatch.setattr(api, "straightened_starts", lambda pose: np.zeros((0, 31), np.float32))
    res0, _ = fit_frame(masks, cams, None, fs, model=hand)
    assert _tip_error(res0, true_tips)[1] > 30.0 and res0.quality.flag != "good"
    assert deep_views(res0.quality.views, fs.quality)
    monkeypatch.setattr(api, "straightened_starts", straightened_starts)
    res, _ = fit_frame(masks, cams, None, fs, model=hand)
    e = _tip_error(res, true_tips)
    # The index recovered; the curled fingers' tips, hidden in the fist, are as before.
    assert res.quality.flag == "good" and e[1] < 3.0 and e.mean() < 4.0
    assert e.max() <= _tip_error(res0, true_tips)[[0, 2, 3, 4]].max() + 1.0


def test_benchmark_case_goes_on_when_the_calibration_is_refused(tmp_path, monkeypatch):
    """A case whose calibration refuses every start (jaxhand's FitError, as the CLI's
    --calibrate-shape gives it) is recorded, not a crash of the whole benchmark: the
    default model's fits stand in the calibrated column, the case says why, and the table
    and the summary name it."""
    from jaxhand.errors import FitError

    rows = {fr: {"tip_mean": 5.0, "tip_max": 9.0, "tips": [5.0] * 5, "flag": "doubtful", "iou": 0.8,
                 "side": "right", "index_mp_deg": d, "ms": 1.0}
            for fr, d in (("open", 0.0), ("mp10", 10.0), ("mp30", 30.0), ("fist", 80.0))}

    def refuse(*a, **k):
        raise FitError("calibrate_shape: the estimated shape is not plausible (stand-in)")

    monkeypatch.setattr(FC, "write_case", lambda case, root: tmp_path)
    monkeypatch.setattr(FB, "read_capture", lambda path: type("Cap", (), {"masks": lambda self, fr: None,
                                                                        "cameras": []})())
    monkeypatch.setattr(FB, "unknown_base_starts", lambda *a, **k: [])
    monkeypatch.setattr(FB, "calibrate_from_starts", refuse)
    monkeypatch.setattr(FB, "fit_capture", lambda cap, settings, model=None: rows)
    r = FB.run_case(FC.Case("procedural0-right", "masks", "4view"), tmp_path, 7)
    assert "not plausible" in r["calibration_failed"] and r["profile"] is None
    assert r["calibrated"] == r["default"]
    assert "calibrated (refused: default model)" in FB.table([r])
    assert "calibration refused" in FB.summary([r]) and r["case"] in FB.summary([r])
