"""``jaxhand.fit.fit_batch``: a batch of frames gives what fitting them one at a time
gives (``fit_paper`` / ``fit_lm`` on the same fields, the fit stage of ``fit_frame``), in
both modes, for both methods; one shape compiles once; bad input is refused by name.
(tests/test_sweep.py checks the sweep's rows, fitted through ``fit_batch``, against
``fit_frame`` end to end.)

Level 8, 4 views and default settings, as the fit tests (one compiled fitter per method).
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxhand import FitError
from jaxhand.carve import carve
from jaxhand.field import build_field
from jaxhand.fit import (BatchFitResult, FitSettings, LMSettings, PaperSettings, fit_batch, fit_lm, fit_paper,
                         make_coverage)
from jaxhand.fit import batch as fb
from jaxhand.parallel import threads
from jaxhand.tracing import trace_count
from jaxhand.sim import base_pose, named_pose, render_silhouettes

LEVEL = 8
POSES = ("paper-mp10", "point")


@pytest.fixture(scope="module")
def frames(hand, cams4):
    masks = [render_silhouettes(hand, named_pose(n), cams4) for n in POSES]
    fields = [build_field(carve(m, cams4, level=LEVEL)) for m in masks]
    covs = [make_coverage(m, cams4) for m in masks]
    starts = np.stack([base_pose(), base_pose()])
    starts[1, 6:] += 0.1  # two different starts
    return masks, fields, covs, starts


def _per_frame(hand, frames, settings: FitSettings):
    """One frame at a time, as ``fit_frame`` fits once it has the field."""
    _, fields, covs, starts = frames
    if settings.method == "paper":
        return [fit_paper(hand, f, p0, settings.paper) for f, p0 in zip(fields, starts)]
    need = settings.lm.objective == "full" and settings.lm.w_cover > 0
    return [fit_lm(hand, f, p0, settings.lm, coverage=c if need else None) for f, p0, c in zip(fields, starts, covs)]


def _check_same(batch: BatchFitResult, ref, atol=1e-4, inside_atol=1e-6):
    assert len(batch) == len(ref)
    for i, (b, r) in enumerate(zip(batch.results(), ref)):
        assert b.method == r.method and b.status == r.status and b.ok == r.ok, i
        assert int(b.iterations) == int(r.iterations), i
        assert np.asarray(b.trace_pose).shape == np.asarray(r.trace_pose).shape
        np.testing.assert_allclose(np.asarray(b.pose), np.asarray(r.pose), atol=atol, rtol=0, err_msg=str(i))
        np.testing.assert_allclose(np.asarray(b.trace_inside), np.asarray(r.trace_inside), atol=inside_atol,
                                   err_msg=str(i))
        np.testing.assert_allclose(np.asarray(b.trace_cost), np.asarray(r.trace_cost), rtol=1e-3,
                                   atol=1e-3, err_msg=str(i))
    np.testing.assert_allclose(np.asarray(batch.inside_rate), [float(r.inside_rate) for r in ref],
                               atol=inside_atol)
    # The two frames really differ: the comparison is per frame, not of one frame twice.
    assert not np.allclose(np.asarray(batch.pose[0]), np.asarray(batch.pose[1]))


def test_vmap_paper_equals_per_frame_and_compiles_once(hand, frames):
    _, fields, _, starts = frames
    ref = _per_frame(hand, frames, FitSettings(method="paper", level=LEVEL))
    before = trace_count("vmapped_core")
    # Padded to 3 (a copy of the last frame), the padding removed from the result.
    out = fit_batch(hand, fields, starts, None, PaperSettings(), mode="vmap", devices=1, pad_to=3)
    assert out.mode == "vmap" and out.batch_size == 3 and out.n_devices == 1 and out.method == "paper"
    assert out.pose.shape == (2, 31) and out.trace_pose.shape == (2, 41, 31)
    _check_same(out, ref)
    traced = trace_count("vmapped_core")
    assert traced == before + 1
    again = fit_batch(hand, fields[::-1], starts[::-1].copy(), None, PaperSettings(), mode="vmap", devices=1, pad_to=3)
    assert trace_count("vmapped_core") == traced  # same shapes: no new trace
    np.testing.assert_allclose(np.asarray(again.pose[1]), np.asarray(out.pose[0]), atol=1e-5)  # frames swapped


def test_vmap_lm_full_equals_per_frame(hand, frames):
    """The batched program rounds differently (XLA fuses it otherwise, and how depends on
    the CPU). Through the first hypothesis round the two runs take the same path: the cost
    rows agree to ~1e-4 relative and the round ends at the same pose (~2e-5 rad), though a
    contour sample's nearest vertex that falls the other way on a near-tie can kick one
    step aside for a row or two (measured on one CPU: 6e-4 rad at row 3 of `point`, back
    to 2e-5 by row 5). After that round, an accept/reject decision of LM that falls the
    other way sends the runs along different paths of a flat valley: measured 0.2-0.5 deg
    on the paper's pose and up to 3 deg on one DOF of `point` from a perturbed start, with
    final costs within 0.4 %. So: the first round's costs and its end closely, the final
    cost closely, and the whole pose's error against the truth alike."""
    _, fields, covs, starts = frames
    ref = _per_frame(hand, frames, FitSettings(method="lm", level=LEVEL))
    s = FitSettings(method="lm", level=LEVEL)
    out = fit_batch(hand, fields, starts, covs, s, mode="vmap", devices=1)
    assert out.method == "lm" and out.batch_size == 2
    k = s.lm.start_steps + 1  # the first round's kept rows
    for i, (b, r, name) in enumerate(zip(out.results(), ref, POSES)):
        assert b.ok and r.ok and np.asarray(b.trace_pose).shape == np.asarray(r.trace_pose).shape
        np.testing.assert_allclose(np.asarray(b.trace_cost)[:k], np.asarray(r.trace_cost)[:k], rtol=1e-3,
                                   err_msg=str(i))
        np.testing.assert_allclose(np.asarray(b.trace_pose)[k - 1], np.asarray(r.trace_pose)[k - 1], atol=1e-4,
                                   rtol=0, err_msg=str(i))
        np.testing.assert_allclose(float(b.trace_cost[-1]), float(r.trace_cost[-1]), rtol=1e-2)
        truth = named_pose(name)
        e_b = np.degrees(np.abs(np.asarray(b.pose) - truth))[6:].mean()
        e_r = np.degrees(np.abs(np.asarray(r.pose) - truth))[6:].mean()
        assert abs(e_b - e_r) < 0.3, (i, e_b, e_r)
    assert not np.allclose(np.asarray(out.pose[0]), np.asarray(out.pose[1]))


def test_loop_on_a_stacked_field_equals_per_frame(hand, frames):
    _, fields, covs, starts = frames
    s = LMSettings(objective="paper")
    ref = _per_frame(hand, frames, FitSettings(method="lm", level=LEVEL, lm=s))
    stacked = fb.stack_frames(fields)  # as build_field of a carve_batch model
    out = fit_batch(hand, stacked, starts, None, s, mode="loop")
    assert out.mode == "loop" and out.batch_size == 1 and out.n_devices == 1
    _check_same(out, ref)
    assert fb.auto_batch_mode("cpu") == "loop" and fb.auto_batch_mode("gpu") == "vmap"


def test_bad_input_is_refused(hand, cams4, frames):
    masks, fields, covs, starts = frames
    with pytest.raises(FitError, match=r"init_poses must have shape \(2, 31\)"):
        fit_batch(hand, fields, starts[:1], None, PaperSettings())
    bad = starts.copy()
    bad[1, 7] = np.nan
    with pytest.raises(FitError, match=r"NaN/inf in frames \[1\]"):
        fit_batch(hand, fields, bad, None, PaperSettings())
    with pytest.raises(FitError, match="needs `coverages`"):
        fit_batch(hand, fields, starts, None, LMSettings())
    with pytest.raises(FitError, match="2 fields"):
        fit_batch(hand, fields, starts, covs[:1], LMSettings())
    with pytest.raises(FitError, match="stacked on a leading batch axis"):
        fit_batch(hand, fields[0], starts[:1], None, PaperSettings())
    other = build_field(carve(masks[0], cams4, level=6))
    with pytest.raises(FitError, match="share one shape"):
        fit_batch(hand, [fields[0], other], starts, None, PaperSettings())
    with pytest.raises(FitError, match="mode must be one of"):
        fit_batch(hand, fields, starts, None, PaperSettings(), mode="pmap")
    with pytest.raises(FitError, match="settings must be"):
        fit_batch(hand, fields, starts, None, "paper")


def test_loop_frames_side_by_side_are_the_frames_one_by_one(hand, frames):
    """The loop's frames run side by side on two threads (``jaxhand.parallel``), each
    fit's hypotheses too: every output is bit for bit what the frames fitted one by one
    on one thread give."""
    _, fields, covs, starts = frames
    s = FitSettings(method="lm", level=LEVEL)
    with threads(1):
        ref = _per_frame(hand, frames, s)
    with threads(2):
        out = fit_batch(hand, fields, starts, covs, s, mode="loop")
    for b, r in zip(out.results(), ref):
        for name in ("pose", "trace_pose", "trace_cost", "trace_inside"):
            assert np.array_equal(np.asarray(getattr(b, name)), np.asarray(getattr(r, name))), name
    assert not np.allclose(np.asarray(out.pose[0]), np.asarray(out.pose[1]))
