"""The foreign-hand benchmark: fits of hands that are not jaxhand's mesh.

    python benchmarks/foreign.py                    # procedural hands, and the robot hands when set up
    python benchmarks/foreign.py --quick            # two procedural hands, masks, 4 views
    python benchmarks/foreign.py --out runs/foreign # where captures, results and the table go
    python benchmarks/foreign.py --variants procedural0-right inspire_right   # colour / 3 views of two hands only
    python benchmarks/foreign.py --config configs/fast.toml --out runs/foreign-fast   # another search

Hands: the procedural population of ``procedural_hands.py`` (own proportions, surface and
kinematics; rendered by jaxhand's rasteriser from their own meshes) and, after
``bash benchmarks/setup_foreign.sh``, the Inspire and Fourier robot hands (left and right)
of ``robot_hands.py``, rendered by MuJoCo. Each hand is seen at its own global pose (the
wrist turned up to 35° and moved up to 25 mm), as masks and as blue-board colour images,
by the 4-view rig and (masks) the 3-view rig; poses ``open``, ``mp10``, ``mp30``, ``fist``,
``pinch`` and two natural random ones (``foreign_cases.py``).

Every frame is fitted as a user would: the hand base and the side unknown (``fit_frame``
with no start pose, ``side="auto"``), level 7, with the default hand model and with a
profile calibrated from the case's ``open`` frame (``calibrate_from_starts``: from that
frame's fit and from its located start, the wrist free; the better explaining profile).
Reported per case and pose: the fingertip error against the hand's own fingertips (mean
of the five, and the largest), the quality flag and mean silhouette IoU, the side found;
per hand: the index MP differences ``mp10 - open`` and ``mp30 - open`` against 10° and
30°, colour against masks, 3 views against 4. The table goes to ``<out>/table.md``
(docs/foreign_hands.md quotes it) and every figure to ``<out>/results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import foreign_cases as FC  # noqa: E402
import robot_hands as RH  # noqa: E402

from jaxhand.capture import read_capture  # noqa: E402
from jaxhand.config import load_config  # noqa: E402
from jaxhand.errors import FitError  # noqa: E402
from jaxhand.files import write_bytes_atomic, write_json_atomic  # noqa: E402
from jaxhand.fit import FitSettings, ShapeSettings, fit_frame  # noqa: E402
from jaxhand.fit.shape import calibrate_from_starts, unknown_base_starts  # noqa: E402
from jaxhand.hand import DOF_INDEX, TIP_NAMES, default_hand, fingertips, mirror_hand  # noqa: E402

PROCEDURAL = ("procedural0-right", "procedural1-left", "procedural2-right", "procedural3-left",
              "procedural4-right", "procedural5-right")
QUICK = ("procedural0-right", "procedural1-left")


def cases(quick: bool, robots: bool, hands=None, variants=None) -> list:
    """The benchmark's cases: every hand as masks with 4 views, then (unless ``quick``) as
    colour images and with 3 views; ``variants`` (hand names) limits the colour and 3-view
    cases to those hands."""
    if hands is None:
        hands = list(QUICK if quick else PROCEDURAL) + ([] if quick or not robots else list(RH.HANDS))
    out = [FC.Case(h, "masks", "4view") for h in hands]
    if not quick:
        more = [h for h in hands if variants is None or h in variants]
        out += [FC.Case(h, "color", "4view") for h in more] + [FC.Case(h, "masks", "3view") for h in more]
    return out


def _tips(model, res) -> np.ndarray:
    hand = model if res.side in ("", model.side) else mirror_hand(model)
    return np.asarray(fingertips(hand, np.asarray(res.pose, np.float32)), np.float64)


def _true_tips(cap, frame) -> np.ndarray:
    t = cap.truth_fingertips(frame)
    return np.stack([t[n] for n in TIP_NAMES])


def calibrate(cap, settings: FitSettings):
    """A profile from the capture's ``open`` frame, as the CLI's ``--calibrate-shape``
    makes it: from that frame's fit with the default model and from its located start
    (side and base found), the one whose poses explain the silhouettes better. Returns
    ``(profile, None)``, or ``(None, message)`` where the calibration refused every start
    (the CLI's error): a user then goes on with the default model."""
    masks = [cap.masks("open")]
    try:
        res = calibrate_from_starts(masks, cap.cameras, unknown_base_starts(masks, cap.cameras, settings),
                                    fit_settings=settings, settings=ShapeSettings(free_wrist=True))
    except FitError as e:
        return None, str(e)
    return res.profile, None


def fit_capture(cap, settings: FitSettings, model=None) -> dict:
    """Per frame: ``{tip_mean, tip_max, tips, flag, iou, side, index_mp_deg, ms}``."""
    out = {}
    for fr in cap.frames:
        masks = cap.masks(fr)
        t0 = time.perf_counter()
        res, _ = fit_frame(masks, cap.cameras, None, settings, model=model)
        ms = (time.perf_counter() - t0) * 1000
        e = np.linalg.norm(_tips(model or default_hand(), res) - _true_tips(cap, fr), axis=1)
        out[fr] = {"tip_mean": float(e.mean()), "tip_max": float(e.max()), "tips": e.round(2).tolist(),
                   "flag": res.quality.flag, "iou": round(res.quality.iou_mean, 4),
                   "ambiguity_mm": round(res.quality.ambiguity_mm, 1), "reasons": list(res.quality.reasons),
                   "side": res.side,
                   "index_mp_deg": math.degrees(float(res.pose[DOF_INDEX["index_mp_flex"]])), "ms": round(ms, 1)}
    return out


def run_case(case, root: Path, level: int, base: FitSettings | None = None) -> dict:
    """One case fitted with the default model and with the profile calibrated on its open
    frame; ``base``: the fit settings (default ``FitSettings()``; the level and the side
    are set here)."""
    path = FC.write_case(case, root / "captures")
    cap = read_capture(path)
    base = base or FitSettings()
    fs = dataclasses.replace(base, level=level, side="auto")
    t0 = time.perf_counter()
    default = fit_capture(cap, fs)
    profile, failed = calibrate(cap, fs)
    # A refused calibration leaves the user with the default model: its fits stand in the
    # calibrated column, and the case says so (``calibration_failed``).
    calibrated = default if profile is None else fit_capture(cap, dataclasses.replace(base, level=level),
                                                             model=profile.model())
    return {"case": case.name, "hand": case.hand, "kind": case.kind, "rig": case.rig, "side": case.side,
            "default": default, "calibrated": calibrated, "seconds": round(time.perf_counter() - t0, 1),
            "profile": None if profile is None else {"scale": profile.scale, "palm_width": profile.palm_width},
            "calibration_failed": failed}


def _mp_diffs(rows) -> tuple:
    o = rows["open"]["index_mp_deg"]
    return rows["mp10"]["index_mp_deg"] - o, rows["mp30"]["index_mp_deg"] - o


def table(results) -> str:
    """The benchmark's markdown table: one row per case and model."""
    lines = ["| case | model | fingertip mean (mm), all poses | fist | max | flags (good/doubtful/failed) | "
             "side found | index MP 10°/30° (measured) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for which in ("default", "calibrated"):
            rows = r[which]
            label = "calibrated (refused: default model)" if which == "calibrated" and r.get("calibration_failed") \
                else which
            tips = [v["tip_mean"] for v in rows.values()]
            flags = [v["flag"] for v in rows.values()]
            sides = sum(v["side"] == r["side"] for v in rows.values())
            d10, d30 = _mp_diffs(rows)
            lines.append(f"| {r['case']} | {label} | {np.mean(tips):.1f} | {rows['fist']['tip_mean']:.1f} | "
                         f"{max(v['tip_max'] for v in rows.values()):.1f} | "
                         f"{flags.count('good')}/{flags.count('doubtful')}/{flags.count('failed')} | "
                         f"{sides}/{len(rows)} | {d10:.1f} / {d30:.1f} |")
    return "\n".join(lines)


def summary(results) -> str:
    """The issue's targets against what was reached (calibrated, level 7)."""
    def pick(kind, rig):
        return [r for r in results if r["kind"] == kind and r["rig"] == rig]

    m4 = pick("masks", "4view")
    allv = [v["tip_mean"] for r in m4 for v in r["calibrated"].values()]
    fists = [r["calibrated"]["fist"]["tip_mean"] for r in m4]
    worst = max((v["tip_max"] for r in m4 for v in r["calibrated"].values()), default=float("nan"))
    d = np.array([_mp_diffs(r["calibrated"]) for r in m4]) if m4 else np.zeros((0, 2))
    out = [f"masks, 4 views, calibrated: fingertip mean {np.mean(allv):.1f} mm over all poses (target <= 8), "
           f"fists {np.mean(fists):.1f} mm (<= 12), largest single fingertip {worst:.1f} mm (no fit above 20)",
           f"index MP differences to the open hand: 10° -> {np.mean(d[:, 0]) if len(d) else float('nan'):.1f}° "
           f"(|err| max {np.abs(d[:, 0] - 10).max() if len(d) else float('nan'):.1f}, target 2), "
           f"30° -> {np.mean(d[:, 1]) if len(d) else float('nan'):.1f}° "
           f"(|err| max {np.abs(d[:, 1] - 30).max() if len(d) else float('nan'):.1f}, target 3)"]
    refused = [r["case"] for r in results if r.get("calibration_failed")]
    if refused:
        out.append(f"calibration refused (the default model's fits stand in): {', '.join(refused)}")
    col = {r["hand"]: r for r in pick("color", "4view")}
    if col:
        diff = [abs(np.mean([v["tip_mean"] for v in col[r["hand"]]["calibrated"].values()])
                    - np.mean([v["tip_mean"] for v in r["calibrated"].values()])) for r in m4 if r["hand"] in col]
        out.append(f"colour images against masks: mean fingertip difference {np.mean(diff):.1f} mm (target 3)")
    v3 = pick("masks", "3view")
    if v3:
        out.append(f"3 views: fingertip mean {np.mean([v['tip_mean'] for r in v3 for v in r['calibrated'].values()]):.1f} "
                   "mm (target <= 12)")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/foreign", help="captures, results.json and table.md go here")
    ap.add_argument("--quick", action="store_true", help="two procedural hands, masks, 4 views")
    ap.add_argument("--level", type=int, default=7)
    ap.add_argument("--no-robots", action="store_true", help="leave out the MuJoCo robot hands")
    ap.add_argument("--hands", nargs="+", default=None, metavar="HAND",
                    help="only these hands (procedural<seed>-<side> or a robot hand name)")
    ap.add_argument("--variants", nargs="+", default=None, metavar="HAND",
                    help="the colour and 3-view cases only for these hands (default: every hand)")
    ap.add_argument("--config", default=None, metavar="TOML",
                    help="fit settings from this config's [fit] / [lm] / [paper] / [init] tables "
                         "(e.g. another search)")
    a = ap.parse_args(argv)
    root = Path(a.out)
    base = load_config(a.config).fit if a.config else FitSettings()
    why = RH.available()
    robots = not a.no_robots and why is None
    if not a.no_robots and why:
        print(f"robot hands left out: {why}")
    results = []
    for case in cases(a.quick, robots, a.hands, a.variants):
        r = run_case(case, root, a.level, base)
        results.append(r)
        c = r["calibrated"]
        print(f"{case.name:34s} default {np.mean([v['tip_mean'] for v in r['default'].values()]):5.1f} mm  "
              f"calibrated {np.mean([v['tip_mean'] for v in c.values()]):5.1f} mm  "
              f"flags {[v['flag'][0] for v in c.values()]}  ({r['seconds']:.0f} s)"
              + (f"  calibration refused: {r['calibration_failed']}" if r["calibration_failed"] else ""), flush=True)
        write_json_atomic(root / "results.json", {"level": a.level, "cases": results})
    text = table(results) + "\n\n" + summary(results) + "\n"
    write_bytes_atomic(root / "table.md", text.encode())
    print("\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
