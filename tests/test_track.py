"""Tracking over a sequence: warm-started accuracy against cold fitting, lost-track
re-initialisation on an injected frame, the ``--track`` CLI, and the shape calibration
inside tracking (``calibrate_frames``, ``--track --calibrate-shape``).

The motion closes the hand from flat to a fist in 10 frames (PIP up to ~12 deg a frame),
the motion on which a single-start warm fit drifts (its error grew past 15 deg); the wrist
is fixed, so the fits run with the wrist frozen and share the fit tests' level-8 compile
of the full solve (default settings)."""

import json

import numpy as np
import pytest

from jaxhand import io as jio
from jaxhand.errors import FitError
from jaxhand.fit import FitSettings, fit_frame, pose_errors
from jaxhand.fit.track import TrackSettings, is_open, track
from jaxhand.hand import default_hand, hand_dims, load_profile
from jaxhand.sim import make_truth, named_pose, render_silhouettes, sequence_poses

LEVEL = 8  # as tests/test_fit.py: one compile of each solve for the whole suite
N = 10
TS = TrackSettings(free_wrist=False)


@pytest.fixture(scope="module")
def seq(hand, cams4):
    P = sequence_poses(N, keys=("flat", "fist"), n_random=0, wrist_mm=0.0)
    masks = [render_silhouettes(hand, p, cams4) for p in P]
    start = P[0].copy()
    start[6:] = 0.0  # flat fingers at the (known) wrist
    return P, masks, start


@pytest.fixture(scope="module")
def tracked(seq, hand, cams4):
    P, masks, start = seq
    return track([(f"{k:02d}", m) for k, m in enumerate(masks)], cams4, start, FitSettings(level=LEVEL), TS,
                 model=hand)


def _mean_err(poses, truth):
    return np.asarray(pose_errors(np.asarray(poses), np.asarray(truth))["mean_deg"])


def test_tracking_accuracy_and_cold_fitting(seq, tracked, hand, cams4):
    P, masks, start = seq
    assert [f.name for f in tracked] == [f"{k:02d}" for k in range(N)]
    assert tracked[0].reinitialised and tracked[0].reason == "first"
    assert not any(f.reinitialised for f in tracked[1:]), [f.reason for f in tracked]
    err = _mean_err(np.stack([f.result.pose for f in tracked]), P)
    assert err.mean() < 4.5 and err.max() < 7.5, err  # measured 3.8, 6.2; single start: 5.0, 9.0
    # cold fitting of the last frames (the fist, where cold fits are hardest)
    cold = [fit_frame(masks[k], cams4, start, FitSettings(level=LEVEL), model=hand)[0].pose for k in (7, 9)]
    cold_err = _mean_err(np.stack(cold), P[[7, 9]])
    assert err[[7, 9]].mean() <= cold_err.mean() + 1.0, (err[[7, 9]], cold_err)
    for f in tracked:
        t = f.result.time_ms
        assert set(t) == {"silhouettes", "carve", "field", "coverage", "fit", "total"}  # coverage: made ahead
        assert t["total"] >= t["fit"] > 0
        # the last rows as the finishing program and final_cost() give them
        assert float(f.result.inside_rate) == float(np.asarray(f.result.trace_inside)[-1])
        assert f.result.final_cost() == float(np.asarray(f.result.trace_cost)[-1])


def test_lost_track_reinitialises(seq, hand, cams4, monkeypatch):
    """A frame of another pose in the middle: the warm fit cannot reach it, the frame is
    judged lost and re-initialised to that pose; the track then comes back. The warm fits
    read outside-distance images with the warm margin (``WARM_MARGIN_PX``), the
    re-initialisation the exact margin of a cold start."""
    import jaxhand.fit.track as T
    from jaxhand.fit.coverage import WARM_MARGIN_PX, make_coverage

    P, masks, start = seq
    other = named_pose("victory")
    frames = [(f"{k:02d}", m) for k, m in enumerate(masks[:7])]
    frames[5] = ("05", render_silhouettes(hand, other, cams4))
    seen = []  # the outside images of every fit_lm call, in order
    fit_lm = T.fit_lm
    monkeypatch.setattr(T, "fit_lm", lambda *a, **k: seen.append(np.asarray(k["coverage"].outside)) or fit_lm(*a, **k))
    out = track(frames, cams4, start, FitSettings(level=LEVEL), TS, model=hand)
    warm = [np.asarray(make_coverage(frames[k][1], cams4, margin=WARM_MARGIN_PX).outside) for k in (1, 5)]
    exact5 = np.asarray(make_coverage(frames[5][1], cams4).outside)
    assert not np.array_equal(warm[1], exact5)  # the margins differ on these views
    np.testing.assert_array_equal(seen[0], warm[0])  # frame 01, warm
    np.testing.assert_array_equal(seen[4], warm[1])  # frame 05's warm fit (01-04 each one call)
    np.testing.assert_array_equal(seen[5], exact5)  # its re-initialisation
    re = [f.name for f in out if f.reinitialised]
    assert "05" in re and out[5].reason in ("inside", "cost", "jump"), [(f.name, f.reason) for f in out]
    assert set(re) <= {"00", "05", "06"}, re
    assert _mean_err(out[5].result.pose, other) < 8.0
    assert _mean_err(out[6].result.pose, P[6]) < 8.0


def test_track_settings_errors():
    with pytest.raises(FitError, match="curl"):
        TrackSettings(curl=1.5)
    with pytest.raises(FitError, match="steps"):
        TrackSettings(steps=0)


def test_cli_track_writes_per_frame_json(seq, hand, cams4, tmp_path, capsys):
    from jaxhand.fit.__main__ import main

    P, masks, start = seq
    names = [f"{k:06d}" for k in range(4)]
    truth = {n: make_truth(hand, P[k]) for k, n in enumerate(names)}
    jio.write_capture(tmp_path / "seq", cams4, {n: masks[k] for k, n in enumerate(names)},
                      truth={"pose_units": {"angles": "deg", "lengths": "mm"},
                             "frames": {n: {"pose": t["pose"], "fingertips_mm": t["fingertips_mm"]}
                                        for n, t in truth.items()}})
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"pose": jio.pose_to_dict(start.astype(np.float64))}))
    rc = main(["--capture", str(tmp_path / "seq"), "--track", "--level", str(LEVEL), "--init", str(init),
               "--out", str(tmp_path / "out")])
    printed = capsys.readouterr().out
    assert rc == 0 and "tracked 4 frames" in printed and "(re)initialisation" in printed
    assert "errors over 4 frame(s): joints mean" in printed and "against the truth's fingertips" in printed
    for k, n in enumerate(names):
        doc = json.loads((tmp_path / "out" / f"{n}.json").read_text())
        assert doc["frame"] == n and doc["reinitialised"] == (k == 0)
        assert doc["lost_reason"] == ("first" if k == 0 else "")
        assert doc["errors"]["mean_deg"] < 5.0
        assert set(doc["time_ms"]) >= {"carve", "field", "fit", "total"}
        assert doc["quality"]["flag"] == "good" and doc["side"] == "right"


@pytest.fixture(scope="module")
def big_seq(cams4):
    """A 1.15x hand closing from flat: the first frames are open hands."""
    big = default_hand(scale=1.15)
    P = sequence_poses(5, keys=("flat", "paper-mp45"), n_random=0, wrist_mm=0.0)
    start = P[0].copy()
    start[6:] = 0.0
    return big, P, [render_silhouettes(big, p, cams4) for p in P], start


def test_tracking_calibrates_on_the_first_open_frames(big_seq, cams4):
    """``calibrate_frames``: after the first open frame the hand's shape is calibrated and
    the rest is tracked with it; the frames say which frames it was calibrated on."""
    big, P, masks, start = big_seq
    ts = TrackSettings(free_wrist=False, calibrate_frames=1)
    out = track([(f"{k:02d}", m) for k, m in enumerate(masks)], cams4, start, FitSettings(level=LEVEL), ts)
    assert out[0].shape is not None and out[0].calibrated_on == ()
    assert all(f.shape is None and f.calibrated_on == ("00",) for f in out[1:])
    assert out[0].shape.profile.calibration["frame_names"] == ["00"]
    assert "calibrate" in out[0].result.time_ms
    dims, true = out[0].shape.dims, hand_dims(big)
    assert dims["hand_length"] == pytest.approx(true["hand_length"], rel=0.025)
    err = _mean_err(np.stack([f.result.pose for f in out[1:]]), P[1:])
    assert err.mean() < 4.0, err
    assert not is_open(out[-1].result, ts)  # paper-mp45: the index is bent past open_deg
    with pytest.raises(FitError, match="calibrate_frames"):
        TrackSettings(calibrate_frames=-1)


def test_cli_track_calibrate_shape_writes_the_profile(big_seq, cams4, tmp_path, capsys):
    from jaxhand.fit.__main__ import main

    big, P, masks, start = big_seq
    names = [f"{k:06d}" for k in range(3)]
    jio.write_capture(tmp_path / "seq", cams4, {n: masks[k] for k, n in enumerate(names)})
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"pose": jio.pose_to_dict(start.astype(np.float64))}))
    rc = main(["--capture", str(tmp_path / "seq"), "--track", "--calibrate-shape", "--level", str(LEVEL),
               "--init", str(init), "--out", str(tmp_path / "out")])
    printed = capsys.readouterr().out
    assert rc == 0 and "calibrated on frame(s) 000000" in printed
    prof = load_profile(tmp_path / "out" / "hand_profile.json")
    assert hand_dims(prof.model())["hand_length"] == pytest.approx(hand_dims(big)["hand_length"], rel=0.025)
    for k, n in enumerate(names):
        doc = json.loads((tmp_path / "out" / f"{n}.json").read_text())
        assert doc["calibrated_on"] == ([] if k == 0 else ["000000"])


def test_contour_stride_thins_the_warm_fits_samples_evenly(seq, cams4):
    """``contour_stride`` k: a warm-started frame's coverage holds every k-th contour sample,
    which is the even sampling at ``N_CONTOUR / k`` of each view (no sample doubled or
    skipped); 1 keeps the coverage as it is; out-of-range strides are refused."""
    from jaxhand.fit.coverage import N_CONTOUR, contour_samples, make_coverage
    from jaxhand.fit.track import _thinned

    masks = seq[1][3]
    cov = make_coverage(masks, cams4)
    assert _thinned(cov, 1) is cov and _thinned(None, 2) is None
    for k in (2, 4):
        thin = _thinned(cov, k)
        want = np.stack([contour_samples(m, N_CONTOUR // k) for m in masks])
        np.testing.assert_array_equal(np.asarray(thin.points), want)
        np.testing.assert_array_equal(np.asarray(thin.outside), np.asarray(cov.outside))
    for bad in (0, 9, 1.5):
        with pytest.raises(FitError, match="contour_stride"):
            TrackSettings(contour_stride=bad)


def test_a_flipped_first_frame_is_recovered(seq, hand, cams4):
    """The first frame is fitted as a single frame is (``fit_frame``): from a start turned
    end for end, with the wrist free, the located starts find the hand, and the warm frames
    after it follow. (The full solve alone stays turned, and the warm fits hold it.)"""
    from jaxhand.geometry import matrix_to_rotvec, rotvecs_to_matrices_np

    P, masks, start = seq
    flipped = np.array(start, np.float64)
    turn = rotvecs_to_matrices_np(np.radians([0.0, 0.0, 180.0]))
    flipped[3:6] = matrix_to_rotvec(turn @ rotvecs_to_matrices_np(flipped[3:6]))
    flipped = flipped.astype(np.float32)
    out = track([(f"{k:02d}", m) for k, m in enumerate(masks[:3])], cams4, flipped, FitSettings(level=LEVEL),
                TrackSettings(), model=hand)
    tips = np.asarray(pose_errors(np.stack([f.result.pose for f in out]), P[:3], hand)["tip_mm"])
    assert tips.max() < 5.0, tips
