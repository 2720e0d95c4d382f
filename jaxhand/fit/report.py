"""What ``python -m jaxhand.fit`` writes and prints for a frame: the result document
(:func:`result_doc`, the ``<out>/<frame>.json``), its errors against the frame's truth
(:class:`Truth`, :func:`errors`) and its printed row (:func:`print_row`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..cpu_options import FITTER_OPTIONS
from ..hand import DOF_NAMES, TIP_NAMES, fingertips, joint_positions
from ..program_cache import cached_jit
from ..tracing import f32
from ..truth import pose_to_dict
from .pose import FINGER_DOFS
from .result import pose_errors

__all__ = ["Truth", "tips_and_joints", "result_doc", "errors", "print_row", "error_summary"]


class Truth(NamedTuple):
    """What a frame's truth gives: ``pose`` (31,) radians / mm or None, and ``tips``
    ``{finger: (3,)}`` mm, the hand's own measured fingertips, or None."""

    pose: object
    tips: dict | None = None


@cached_jit(cpu_options=FITTER_OPTIONS)
def tips_and_joints(model, pose):
    """Fingertips (5, 3) and joint centres (B, 3) mm of one pose: one compiled program."""
    return fingertips(model, pose), joint_positions(model, pose)


def result_doc(model, res, truth, frame, fs) -> dict:
    """The result document of one frame (``<out>/<frame>.json``): ``res`` (a
    :class:`~jaxhand.fit.result.FitResult`) fitted with ``model`` under the settings ``fs``,
    with its errors where the frame has a ``truth`` (:class:`Truth`)."""
    pose = np.asarray(res.pose, np.float64)
    tips, joints = (np.asarray(a, np.float64) for a in tips_and_joints(model, f32(pose)))
    it = int(res.iterations)
    doc = {
        "frame": frame, "method": res.method, "level": fs.level,
        "objective": fs.lm.objective if res.method == "lm" else "paper",
        "ok": bool(res.ok), "status": res.status,
        "pose": pose_to_dict(pose), "pose_units": {"angles": "deg", "lengths": "mm"},
        "fingertips_mm": {n: tips[i].round(3).tolist() for i, n in enumerate(TIP_NAMES)},
        "joints_mm": {n: joints[i].round(3).tolist() for i, n in enumerate(model.bone_names)},
        "side": model.side, "quality": res.quality.to_dict() if res.quality is not None else None,
        "views": {"consistency": res.consistency.to_dict() if res.consistency is not None else None,
                  "dropped": list(res.dropped)},
        "inside_rate": float(res.inside_rate), "iterations": it,
        "time_ms": {k: round(float(v), 3) for k, v in res.time_ms.items()},
        "trace": {"cost": np.asarray(res.trace_cost)[: it + 1].round(5).tolist(),
                  "inside_rate": np.asarray(res.trace_inside)[: it + 1].round(5).tolist()},
    }
    if truth is not None:
        doc["errors"] = errors(model, res, truth, tips)
        if truth.pose is not None:  # angles only for the trace (no program whose shape follows its length)
            doc["trace"]["mean_error_deg"] = np.asarray(
                pose_errors(np.asarray(res.trace_pose)[: it + 1], truth.pose)["mean_deg"]).round(4).tolist()
    return doc


def errors(model, res, truth: Truth, tips) -> dict:
    """The result's errors against the frame's truth: the finger angles (where it gives a
    pose) and the fingertips, against the truth's measured fingertips where it gives them
    (the hand's own: a hand that is not jaxhand's mesh puts them elsewhere than the model
    drawn at its pose), else against the true pose drawn by the fitted model."""
    out = {}
    if truth.pose is not None:
        ef = pose_errors(np.asarray(res.pose, np.float64), truth.pose)
        out.update(mean_deg=float(ef["mean_deg"]), max_deg=float(ef["max_deg"]))
        out["per_dof_deg"] = {DOF_NAMES[i]: float(v) for i, v in zip(FINGER_DOFS, ef["per_dof_deg"])}
    if truth.tips:
        names = [n for n in TIP_NAMES if n in truth.tips]
        true_tips, ref = np.stack([truth.tips[n] for n in names]), _MEASURED
        tips = tips[[TIP_NAMES.index(n) for n in names]]
    else:  # the truth's fingertips from the program that gave the fit's
        names = list(TIP_NAMES)
        true_tips, ref = np.asarray(tips_and_joints(model, f32(truth.pose))[0], np.float64), _DRAWN
    e = np.linalg.norm(tips - true_tips, axis=-1)
    out.update(fingertips_mm=float(e.mean()), fingertips_max_mm=float(e.max()),
               per_tip_mm={n: round(float(v), 3) for n, v in zip(names, e)}, fingertips_against=ref)
    return out


def print_row(d):
    t = d["time_ms"]
    q = d["quality"]
    s = (f"  {d['frame']}: {d['method']:5s} {d['status']:9s} it {d['iterations']:3d}  {d['side']:5s} "
         f"quality {q['flag']:8s} (IoU {q['iou_mean']:.3f}, worst view {q['iou_min']:.3f}"
         + (f", another fit as good {q['ambiguity_mm']:.0f} mm away" if q.get("ambiguity_mm", 0.0) >= 1.0 else "")
         + ")  "
         f"inside {d['inside_rate']:.3f}  "
         + (f"init {t['init']:.0f} ms  " if t.get("init") else "")
         + f"carve {t['carve']:.1f} ms  field {t['field']:.1f} ms  fit {t['fit']:.1f} ms  total {t['total']:.1f} ms")
    if q["reasons"]:
        s += "\n      " + "; ".join(q["reasons"])
    if d["views"]["dropped"]:
        s += f"\n      views left out of the fit: {d['views']['dropped']}"
    if "errors" in d:
        e = d["errors"]
        angles = f"error mean {e['mean_deg']:.2f} deg, max {e['max_deg']:.2f} deg, " if "mean_deg" in e else "error: "
        worst = _farthest(e)
        against = f", against {_AGAINST[_MEASURED]}" if e["fingertips_against"] == _MEASURED else ""
        s += (f"\n      {angles}fingertips {e['fingertips_mm']:.2f} mm (largest: {worst} "
              f"{e['per_tip_mm'][worst]:.1f} mm{against})")
    print(s)


# ``fingertips_against``: the truth's own fingertips, or its pose drawn by the fitted model
_MEASURED, _DRAWN = "truth fingertips", "truth pose, drawn"
_AGAINST = {_MEASURED: "the truth's fingertips", _DRAWN: "the truth's pose drawn by the model"}


def _farthest(e) -> str:
    """The finger of an ``errors`` entry whose fingertip is farthest off."""
    return max(e["per_tip_mm"], key=e["per_tip_mm"].get)


def error_summary(docs) -> str | None:
    """One line over the result documents that have errors: the mean joint error, the mean
    fingertip error and the farthest fingertip (its frame and finger), and what the
    fingertips were measured against; ``None`` when no document has errors."""
    errs = [(d["frame"], d["errors"]) for d in docs if "errors" in d]
    if not errs:
        return None
    parts = [f"errors over {len(errs)} frame(s):"]
    deg = [e["mean_deg"] for _, e in errs if "mean_deg" in e]
    if deg:
        parts.append(f"joints mean {np.mean(deg):.2f} deg;")
    frame, far = max(errs, key=lambda fe: fe[1]["fingertips_max_mm"])
    finger = _farthest(far)
    refs = " / ".join(_AGAINST[r] for r in sorted({e["fingertips_against"] for _, e in errs}))
    parts.append(f"fingertips mean {np.mean([e['fingertips_mm'] for _, e in errs]):.2f} mm, largest "
                 f"{far['fingertips_max_mm']:.1f} mm ({frame}, {finger}; against {refs})")
    return " ".join(parts)
