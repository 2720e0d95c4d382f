"""Bad input gets a named error before any work starts, or a flagged result: every case of
the reliability issue's tables (command-line flags and files, lossy or all-white masks, a
view that disagrees with the others, units mistakes, messages in the user's language)."""

from __future__ import annotations

import importlib
import warnings

import numpy as np
import pytest

from jaxhand import files
from jaxhand.camera import WORKSPACE_CENTER, cameras_to_dicts, rig
from jaxhand.capture import parse_cameras_doc, read_capture, write_capture
from jaxhand.carve import carve, view_consistency
from jaxhand.errors import CaptureError, CarveError, JaxhandError, JaxhandWarning, OctreeOverflowError, SilhouetteError
from jaxhand.fit import FitSettings, fit_frame
from jaxhand.fit import __main__ as cli
from jaxhand.hand import default_hand
from jaxhand.sim import base_pose, make_truth, named_pose, render_silhouettes


@pytest.fixture(scope="module")
def cams():
    return rig("4view")


@pytest.fixture(scope="module")
def pinch(cams):
    return render_silhouettes(default_hand(), named_pose("pinch"), cams)


@pytest.fixture
def capture(tmp_path, cams, pinch):
    return write_capture(tmp_path / "cap", cams, {"000000": pinch}, truth=make_truth(default_hand(), named_pose("pinch")))


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if the command line starts fitting (so an error came first)."""
    def boom(*a, **k):
        raise AssertionError("the fit started before the bad input was refused")
    monkeypatch.setattr(cli, "fit_frame", boom)
    monkeypatch.setattr(cli, "locate", boom)
    monkeypatch.setattr(cli, "render_silhouettes", boom)


def _refused(args, capsys, *patterns):
    assert cli.main(args + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    for p in patterns:
        assert p in err, err
    return err


def test_out_is_a_file_or_unwritable(tmp_path, capture, capsys, no_work, monkeypatch):
    f = tmp_path / "afile"
    f.write_text("x")
    _refused(["--capture", str(capture), "--out", str(f)], capsys, "--out", "is a file")
    _refused(["--capture", str(capture), "--out", str(f / "sub")], capsys, "--out", "cannot write there")

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(files.tempfile, "mkstemp", denied)  # as root a read-only folder is writable
    _refused(["--capture", str(capture), "--out", str(tmp_path / "ro")], capsys, "--out", "permission denied")


def test_field_near_flag_reaches_the_fit(capture, monkeypatch):
    """``--field-near`` sets ``FitSettings.field_near`` of the fit (the default: None)."""
    seen = []

    class Stop(Exception):
        pass

    def spy(masks, cams, start, fs, **kw):
        seen.append(fs.field_near)
        raise Stop

    monkeypatch.setattr(cli, "fit_frame", spy)
    for extra, want in ((["--field-near", "192"], 192), ([], None)):
        with pytest.raises(Stop):
            cli.main(["--capture", str(capture), "--quiet"] + extra)
        assert seen[-1] == want


def test_init_frames_and_numeric_flags(tmp_path, capture, capsys, no_work):
    init = tmp_path / "init.json"
    init.write_text("[1, 2, 3]")
    _refused(["--capture", str(capture), "--init", str(init)], capsys, "--init", "JSON object", "list")
    _refused(["--capture", str(capture), "--frames", "a:b"], capsys, "--frames 'a:b'", "whole numbers")
    _refused(["--capture", str(capture), "--frames", "5:9"], capsys, "selects no frame", "1 frame(s)")
    for flag in ("--level", "--iterations", "--field-level", "--field-near"):
        _refused(["--capture", str(capture), flag, "0"], capsys, f"{flag} 0: must be")
    _refused(["--capture", str(capture), "--level", "6", "--field-level", "7"], capsys, "finer than --level")
    _refused(["--capture", str(capture), "--track", "--contour-stride", "0"], capsys, "--contour-stride 0: must be")
    _refused(["--capture", str(capture), "--drop-view", "nope"], capsys, "--drop-view nope", "front")


def test_jpeg_masks_are_thresholded_and_warned_about(tmp_path, cams, pinch):
    """JPEG's ringing is grey, not hand: thresholded at 127 the masks equal the PNG ones
    (counting every non-zero pixel they grew by several per cent); lossy files are
    warned about, naming the cameras; a 0/1 mask still counts its ones."""
    write_capture(tmp_path / "jpg", cams, {"a": pinch}, suffix=".jpg")
    with pytest.warns(JaxhandWarning, match="JPEG"):
        cap = read_capture(tmp_path / "jpg")
    raw, m = cap.image("a"), cap.masks("a")
    assert (raw > 0).sum() > 1.03 * (pinch > 0).sum()  # what the old non-zero rule saw
    iou = ((m > 0) & (pinch > 0)).sum() / ((m > 0) | (pinch > 0)).sum()
    assert iou > 0.995
    # one camera's file a JPEG: the warning names it
    write_capture(tmp_path / "one", cams, {"a": pinch})
    (tmp_path / "one" / "side" / "a.png").rename(tmp_path / "one" / "side" / "a.jpg")
    files.write_image_atomic(tmp_path / "one" / "side" / "a.jpg", pinch[1])
    with pytest.warns(JaxhandWarning, match=r"\['side'\]"):
        read_capture(tmp_path / "one")
    write_capture(tmp_path / "bits", cams, {"a": (pinch > 0).astype(np.uint8)})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(read_capture(tmp_path / "bits").masks("a"), pinch)


def test_an_all_white_mask_is_an_error_in_a_mask_capture(tmp_path, cams, pinch):
    m = pinch.copy()
    m[2] = 255
    write_capture(tmp_path / "w", cams, {"a": m})
    with pytest.raises(SilhouetteError, match=r"top.*all-white or inverted"):
        read_capture(tmp_path / "w").masks("a")
    m[2] = 0
    write_capture(tmp_path / "e", cams, {"a": m})
    with pytest.raises(SilhouetteError, match=r"top.*empty"):
        read_capture(tmp_path / "e").masks("a")


def test_a_shifted_view_is_named_before_the_fit(cams, pinch):
    """A view 40 px off (a calibration or synchronisation error) is not explained by the
    other views' hull: named disagreeing. Consistent views (this hand and another pose)
    are not."""
    assert view_consistency(pinch, cams).disagreeing == ()
    shifted = pinch.copy()
    shifted[1] = np.roll(pinch[1], 40, axis=1)
    c = view_consistency(shifted, cams)
    assert c.disagreeing == ("side",)
    side = next(v for v in c.views if v.camera == "side")
    assert side.explained < 0.6 and all(v.explained > 0.6 for v in c.views if v.camera in ("front", "oblique"))
    assert "side" in c.to_dict()["disagreeing"]
    # the count of every view's hull read from the fit's own level-7 carve, and each view
    # left out through the fit's own program (that view's mask all hand over the
    # workspace's rectangle), read at level 6: the same report as carving the other views
    # alone at level 6; also in a workspace smaller than the views (300 mm), where hand
    # pixels outside its rectangle would be refused
    consistency = importlib.import_module("jaxhand.carve.consistency")
    for m, size in ((pinch, 512.0), (shifted, 512.0), (pinch, 300.0)):
        vm7 = carve(m, cams, level=7, allow_empty=True, size=size)
        assert vm7.n_occupied_at(6) == carve(m, cams, level=6, allow_empty=True, size=size).n_occupied
        assert vm7.n_occupied_at(7) == vm7.n_occupied
        alone = view_consistency(m, cams, size=size)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(consistency, "carve_with_room", None)  # nothing carved alone
            assert view_consistency(m, cams, full=vm7, size=size) == alone
    with pytest.raises(CarveError, match="same workspace"):
        view_consistency(pinch, cams, full=carve(pinch, cams, level=7, center=np.add(WORKSPACE_CENTER, (5.0, 0, 0))))


def test_three_views_whose_pairs_overflow_the_octree_are_checked(cams):
    """Front, side and oblique without the top view: the hull of front and oblique holds
    more GRAY octants than the default capacity (it raised an overflow out of the view
    check, before the fit). The check retries those carves with the room the overflow
    suggests: the views agree, and the fit runs."""
    hand = default_hand()
    three = [c for c in cams if c.name != "top"]
    p = named_pose("flat")
    masks = render_silhouettes(hand, p, three)
    with pytest.raises(OctreeOverflowError) as e:
        carve(masks[[0, 2]], [three[0], three[2]], level=6, allow_empty=True)
    assert e.value.suggested > 0 and isinstance(e.value, CarveError)
    c = view_consistency(masks, three)
    assert c.disagreeing == () and all(v.explained > 0.9 for v in c.views), c
    start = p.copy()
    start[6:] = 0.0
    res, _ = fit_frame(masks, three, start, FitSettings(), model=hand)
    assert res.ok and res.consistency == c
    # A fit's own carve of those two views alone (level 7) overflows too: it is given the room.
    from jaxhand.fit.api import carve_and_field
    two = [three[0], three[2]]
    with pytest.raises(OctreeOverflowError):
        carve(masks[[0, 2]], two, level=7)
    with pytest.warns(RuntimeWarning, match="does not fit"):  # two views: a hull larger than the crop
        vm, field, _ = carve_and_field(masks[[0, 2]], two, FitSettings())
    assert vm.level == 7 and vm.n_occupied > 0 and not bool(field.empty) and bool(field.truncated)


def test_the_view_check_falls_back_when_the_fits_carve_fails(cams, pinch, monkeypatch):
    """The view check reads its count from the fit's own carve; where that carve raises
    (here made to, as an overflow would), the check carves its own coarse model and the fit
    carves as before: the same report and the same pose."""
    import jaxhand.fit.api as api
    hand = default_hand()
    res0, _ = fit_frame(pinch, cams, base_pose(), FitSettings(), model=hand)
    real = api.carve_with_room

    def failing(masks, cameras, **kw):
        if kw.get("allow_empty"):
            raise CarveError("octree overflow (made up)")
        return real(masks, cameras, **kw)

    monkeypatch.setattr(api, "carve_with_room", failing)
    res1, _ = fit_frame(pinch, cams, base_pose(), FitSettings(), model=hand)
    assert res1.consistency == res0.consistency and res1.consistency.disagreeing == ()
    np.testing.assert_array_equal(np.asarray(res1.pose), np.asarray(res0.pose))


def test_a_view_from_another_frame_is_flagged_and_can_be_left_out(cams, pinch):
    """The top view's mask from another pose carves little away, but the fitted model
    explains it far worse than the others: the frame is not good and names the view;
    with drop_disagreeing the fit leaves it out and recovers the pose."""
    hand = default_hand()
    m = pinch.copy()
    m[2] = render_silhouettes(hand, named_pose("fist"), cams)[2]
    res, _ = fit_frame(m, cams, base_pose(), FitSettings(), model=hand)
    assert res.quality.flag != "good" and "top" in res.quality.disagreeing
    res2, _ = fit_frame(m, cams, base_pose(), FitSettings(drop_disagreeing=True), model=hand)
    assert res2.dropped == ("top",) and res2.quality.flag == "doubtful"
    from jaxhand.fit import pose_errors
    e = pose_errors(np.asarray(res2.pose), named_pose("pinch"), hand)
    assert float(e["tip_mm"]) < 3.0


def test_metres_in_a_file_that_says_mm(cams):
    doc = {"units": "mm", "cameras": cameras_to_dicts(cams)}
    for c in doc["cameras"]:
        c["t"] = [x / 1000.0 for x in c["t"]]
    with pytest.raises(CaptureError, match="look like metres"):
        parse_cameras_doc(doc, "cameras.json")


def test_messages_speak_the_users_language(tmp_path, cams, pinch, capsys):
    """An empty view: the Python error names the API argument, the command line does not."""
    m = pinch.copy()
    m[0] = 0
    with pytest.raises(SilhouetteError) as info:
        carve(m, cams, level=6)
    assert "allow_empty=True" in str(info.value)
    assert "allow_empty" not in info.value.for_cli() and "front" in info.value.for_cli()
    e = JaxhandError("broken", hint="pass x=1", cli_hint="give --x 1")
    assert str(e) == "broken; pass x=1" and e.for_cli() == "broken; give --x 1"
