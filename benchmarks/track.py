"""Tracking benchmark: a smooth simulated motion (jaxhand.sim.sequence_poses: open -> fist
-> open -> pinch -> spread -> random poses, the wrist drifting), silhouettes given,
tracked end to end (carve -> field -> warm-started fit) and cold-fitted frame by frame.

    python benchmarks/track.py                      # 100 frames, level 7, 4 views
    python benchmarks/track.py --n 200 --cold-every 10
    python benchmarks/track.py --ablation           # also the single-start tracker
    python benchmarks/track.py --hand procedural0-right --calibrate-frames 2   # a foreign hand

``--hand``: whose silhouettes are tracked: ``own`` (jaxhand's own mesh, the default), a
procedural foreign hand ``procedural<seed>-<right|left>`` (benchmarks/procedural_hands.py:
its own proportions and surface, rendered from its own mesh) or a robot hand rendered by
MuJoCo (``inspire_right`` ...; benchmarks/robot_hands.py, after ``bash
benchmarks/setup_foreign.sh``), tracked with the default model of its side;
``--calibrate-frames K`` calibrates the hand's shape on the first K open frames inside
tracking (``TrackSettings.calibrate_frames``) and tracks the rest with that profile. On a
foreign hand the fingertip errors are against that hand's own fingertips.

Prints frames/s, the per-stage medians in the layout of the paper's Table 1, the
re-initialisations, and joint / fingertip errors of tracking against cold fitting of the
same frames. Times are medians after a warm-up (a short sequence that compiles every
path); the compile time is reported apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from jaxhand import rig
from jaxhand.fit import FitSettings, fit_frame, pose_errors
from jaxhand.fit.track import TrackSettings, track
from jaxhand.fit.api import hands_for
from jaxhand.fit.result import batch_fingertips
from jaxhand.hand import default_hand
from jaxhand.sim import render_silhouettes, sequence_poses

sys.path.insert(0, str(Path(__file__).resolve().parent))
import foreign_cases as FC  # noqa: E402
import robot_hands as RH  # noqa: E402  (MuJoCo is imported only for a robot hand)

STAGES = (("silhouettes / capture", ("silhouettes",)),
          ("voxel model (carve + field + contours)", ("carve", "field", "coverage")),
          ("pose estimation (fit)", ("fit",)), ("total", ("total",)))


def _scene(name: str, cams, P):
    """``(model, masks per frame, true fingertips (n, 5, 3) mm or None)``: ``own`` renders
    jaxhand's default mesh (its tips are the model's); otherwise a foreign hand
    (``foreign_cases.Foreign``: procedural or robot), tracked with the default model of its
    side."""
    if name == "own":
        model = default_hand()
        render_silhouettes(model, P[0], cams)  # compile the renderer before the timed frames
        return model, [render_silhouettes(model, p, cams) for p in P], None
    try:
        hand = FC.Foreign(name, cams)
    except ValueError:
        raise SystemExit(f"--hand: 'own', 'procedural<seed>-<right|left>' or one of {RH.HANDS}, got {name!r}")
    try:
        masks, tips = [hand.masks(p) for p in P], np.stack([hand.tips(p) for p in P])
    finally:
        hand.close()
    return hands_for(FitSettings(side=hand.side))[0], masks, tips


def _models(out, model):
    """The model each tracked frame was fitted with (a calibration inside tracking changes
    it after the frame it ran on)."""
    models = []
    for f in out:
        models.append(model)
        if f.shape is not None:
            model = f.shape.model
    return models


def _errors(models, poses, truth, true_tips=None):
    """Per frame the mean finger joint error (deg) and the mean fingertip error (mm): against
    the truth's pose drawn by the same model, or against ``true_tips`` (a foreign hand's)."""
    poses = np.asarray(poses)
    e = pose_errors(poses, np.asarray(truth), models[0])
    if true_tips is None and all(m is models[0] for m in models):
        return np.asarray(e["mean_deg"]), np.asarray(e["tip_mm"])
    def drawn(P):  # each pose's fingertips, drawn by its frame's model
        return np.stack([np.asarray(batch_fingertips(m, np.asarray(P)[k:k + 1]))[0] for k, m in enumerate(models)])
    tips = drawn(poses)
    if true_tips is None:
        true_tips = drawn(truth)
    return np.asarray(e["mean_deg"]), np.linalg.norm(tips - true_tips, axis=-1).mean(-1)


def _table(rows):
    """rows: {column name: list of time_ms dicts}"""
    names = list(rows)
    print(f"  {'stage (median ms)':40s}" + "".join(f"{n:>16s}" for n in names))
    for label, keys in STAGES:
        cells = []
        for n in names:
            t = rows[n]
            cells.append(f"{np.median([sum(d.get(k, 0.0) for k in keys) for d in t]):16.1f}" if t else f"{'-':>16s}")
        print(f"  {label:40s}" + "".join(cells))


def run_track(model, cams, masks, truth, fs, ts, label, true_tips=None):
    frames = [(f"{k:06d}", m) for k, m in enumerate(masks)]
    t0 = time.perf_counter()
    out = track(frames, cams, _start(truth), fs, ts, model=model)
    wall = time.perf_counter() - t0
    poses = np.stack([np.asarray(f.result.pose) for f in out])
    models = _models(out, model)
    err, tip = _errors(models, poses, truth, true_tips)
    n_re = sum(f.reinitialised for f in out)
    reasons = {}
    for f in out:
        if f.reason:
            reasons[f.reason] = reasons.get(f.reason, 0) + 1
    warm = [f.result.time_ms for f in out if not f.reinitialised]
    print(f"\n== {label}: {len(out)} frames in {wall:.2f} s = {len(out) / wall:.1f} frames/s end to end "
          f"(first frame's full solve included); {n_re} (re)initialisation(s) {reasons}")
    print(f"  joint error mean {err.mean():.2f} deg, p95 {np.percentile(err, 95):.2f} deg, max {err.max():.2f} deg;"
          f" fingertips mean {tip.mean():.2f} mm, p95 {np.percentile(tip, 95):.2f} mm")
    cal = [f for f in out if f.shape is not None]
    if cal:
        c = cal[0]
        on = list(c.shape.profile.calibration["frame_names"])
        print(f"  calibrated inside tracking after frame {c.name} (on {on}),"
              f" {c.result.time_ms.get('calibrate', 0.0) / 1e3:.1f} s; frames after it: joint error mean "
              f"{err[int(c.name) + 1:].mean():.2f} deg, fingertips mean {tip[int(c.name) + 1:].mean():.2f} mm")
    elif ts.calibrate_frames:
        print(f"  no calibration: fewer than {ts.calibrate_frames} tracked frames were open hands")
    return {"frames": out, "wall_s": wall, "fps": len(out) / wall, "err": err, "tip": tip, "n_reinit": n_re,
            "warm_times": warm, "reasons": reasons, "models": models}


def _start(truth):
    """The first frame's start: flat fingers at the first frame's wrist (a known start,
    as a user would give with --init)."""
    s = np.zeros_like(truth[0])
    s[:6] = truth[0][:6]
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="frames of the motion (default 100)")
    ap.add_argument("--level", type=int, default=7)
    ap.add_argument("--rig", default="4view")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cold-every", type=int, default=5, help="cold-fit every k-th frame (1: all)")
    ap.add_argument("--no-prefetch", action="store_true", help="also time without the carving thread")
    ap.add_argument("--ablation", action="store_true", help="also run the single-start tracker (curl 0, 10 steps)")
    ap.add_argument("--json", default=None, help="write the figures to this file")
    ap.add_argument("--hand", default="own",
                    help="'own' (jaxhand's mesh), procedural<seed>-<right|left>, or a robot hand (inspire_right ...)")
    ap.add_argument("--calibrate-frames", type=int, default=0,
                    help="calibrate the hand's shape on the first K open frames inside tracking (0: off)")
    ap.add_argument("--contour-stride", type=int, default=TrackSettings().contour_stride,
                    help="a tracked frame's coverage term uses every k-th contour sample "
                         "(TrackSettings.contour_stride)")
    ap.add_argument("--smooth", type=float, default=TrackSettings().smooth, help="TrackSettings.smooth")
    ap.add_argument("--steps", type=int, default=TrackSettings().steps, help="TrackSettings.steps (the polish)")
    ap.add_argument("--hyp-steps", type=int, default=TrackSettings().hyp_steps, help="TrackSettings.hyp_steps")
    ap.add_argument("--open-deg", type=float, default=TrackSettings().open_deg,
                    help="TrackSettings.open_deg: a frame is open for the calibration below this flexion")
    args = ap.parse_args(argv)

    cams = rig(args.rig)
    P = sequence_poses(args.n, seed=args.seed)
    t1 = time.perf_counter()
    model, masks, true_tips = _scene(args.hand, cams, P)
    t_sil = (time.perf_counter() - t1) * 1000 / args.n
    step = np.degrees(np.abs(np.diff(P[:, 6:], axis=0))).max(1)
    print(f"sequence: {args.n} frames of {args.hand if true_tips is not None else 'jaxhand' + chr(39) + 's own mesh'}"
          f" ({model.side} hand model), {len(cams)} views, level {args.level} ({512 / 2 ** args.level:g} mm voxels); "
          f"largest finger joint change per frame: median {np.median(step):.1f} deg, max {step.max():.1f} deg; "
          f"wrist drift {np.ptp(P[:, 0:3], 0).max():.0f} mm; silhouettes given (rendered in "
          f"{t_sil:.1f} ms a frame, not counted)")

    fs = FitSettings(level=args.level)
    ts = TrackSettings(calibrate_frames=args.calibrate_frames, contour_stride=args.contour_stride, smooth=args.smooth,
                       steps=args.steps, hyp_steps=args.hyp_steps, open_deg=args.open_deg)
    # Warm-up: every path compiles (first-frame solve, warm solve, a re-initialisation).
    t0 = time.perf_counter()
    track([(str(k), masks[k]) for k in (0, 1, 2)], cams, _start(P), fs, ts, model=model)
    track([(str(k), masks[k]) for k in (0, args.n // 3, 1)], cams, _start(P), fs, ts, model=model)
    compile_s = time.perf_counter() - t0
    print(f"compile + warm-up: {compile_s:.1f} s (not in the figures below)")

    runs = {"tracking": run_track(model, cams, masks, P, fs, ts, "tracking", true_tips)}
    if args.no_prefetch:
        runs["no prefetch"] = run_track(model, cams, masks, P, fs, dataclasses.replace(ts, prefetch=0),
                                        "tracking, no carving thread", true_tips)
    if args.ablation:
        single = dataclasses.replace(ts, curl=0.0, steps=10)
        run_track(model, cams, masks[:2], P[:2], fs, single, "warm-up single start")
        runs["single start"] = run_track(model, cams, masks, P, fs, single, "single-start tracker (curl 0, 10 steps)",
                                         true_tips)

    # Cold: the full multi-start solve of every k-th frame from flat fingers at the true
    # wrist of the first frame, wrist free (what fitting each frame alone does).
    idx = np.arange(0, args.n, args.cold_every)
    # With a calibration inside tracking, the cold fits use the calibrated model too.
    cold_model = runs["tracking"]["models"][-1]
    cold_fs = dataclasses.replace(fs, lm=dataclasses.replace(fs.lm, freeze_wrist=False))
    fit_frame(masks[0], cams, _start(P), cold_fs, model=cold_model)  # compile
    cold, cold_t = [], []
    for k in idx:
        r, _ = fit_frame(masks[k], cams, _start(P), cold_fs, model=cold_model)
        cold.append(np.asarray(r.pose))
        cold_t.append(r.time_ms)
    ce, ctip = _errors([cold_model] * len(idx), np.stack(cold), P[idx], None if true_tips is None else true_tips[idx])
    tr = runs["tracking"]
    te, ttip = tr["err"][idx], tr["tip"][idx]
    print(f"\n== tracking vs cold fitting on the same {len(idx)} frames (every {args.cold_every}th)"
          f"{', cold with the calibrated model' if cold_model is not model else ''} ==")
    print(f"  {'':10s}{'joint mean':>12s}{'joint p95':>12s}{'tip mean':>12s}{'tip p95':>12s}{'frames/s':>10s}")
    print(f"  {'tracking':10s}{te.mean():12.2f}{np.percentile(te, 95):12.2f}{ttip.mean():12.2f}"
          f"{np.percentile(ttip, 95):12.2f}{tr['fps']:10.1f}")
    cfps = 1000.0 / np.median([t["total"] for t in cold_t])
    print(f"  {'cold':10s}{ce.mean():12.2f}{np.percentile(ce, 95):12.2f}{ctip.mean():12.2f}"
          f"{np.percentile(ctip, 95):12.2f}{cfps:10.1f}")
    print("  (deg, deg, mm, mm)")

    print("\n== per-stage medians, the paper's Table 1 layout (ms; tracked frames exclude re-initialisations) ==")
    cols = {n: r["warm_times"] for n, r in runs.items()}
    cols["cold"] = cold_t
    _table(cols)
    print("  (with the carving thread, carve + field of the next frame overlap this frame's fit: "
          "the frame rate is above 1000 / total)")
    if args.json:
        doc = {"n": args.n, "hand": args.hand, "calibrate_frames": args.calibrate_frames,
               "contour_stride": args.contour_stride, "smooth": args.smooth, "steps": args.steps,
               "hyp_steps": args.hyp_steps, "open_deg": args.open_deg, "level": args.level, "views": len(cams), "compile_s": compile_s,
               "tracking": {k: {"fps": r["fps"], "n_reinit": r["n_reinit"], "err_mean_deg": float(r["err"].mean()),
                                "err_p95_deg": float(np.percentile(r["err"], 95)), "tip_mean_mm": float(r["tip"].mean()),
                                "median_ms": {s: float(np.median([t[s] for t in r["warm_times"]]))
                                              for s in ("carve", "field", "fit", "total")}}
                            for k, r in runs.items()},
               "cold": {"frames": idx.tolist(), "err_mean_deg": float(ce.mean()), "tip_mean_mm": float(ctip.mean()),
                        "median_ms": {s: float(np.median([t[s] for t in cold_t])) for s in ("carve", "field", "fit", "total")}},
               "tracking_on_cold_frames": {"err_mean_deg": float(te.mean()), "tip_mean_mm": float(ttip.mean())}}
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
