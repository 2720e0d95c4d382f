"""Tracking benchmark: a smooth simulated motion (jaxhand.sim.sequence_poses: open -> fist
-> open -> pinch -> spread -> random poses, the wrist drifting), silhouettes given,
tracked end to end (carve -> field -> warm-started fit) and cold-fitted frame by frame.

    python benchmarks/track.py                      # 100 frames, level 7, 4 views
    python benchmarks/track.py --n 200 --cold-every 10
    python benchmarks/track.py --ablation           # also the single-start tracker

Prints frames/s, the per-stage medians in the layout of the paper's Table 1, the
re-initialisations, and joint / fingertip errors of tracking against cold fitting of the
same frames. Times are medians after a warm-up (a short sequence that compiles every
path); the compile time is reported apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from jaxhand import rig
from jaxhand.fit import FitSettings, fit_frame, pose_errors
from jaxhand.fit.track import TrackSettings, track
from jaxhand.hand import default_hand
from jaxhand.sim import render_silhouettes, sequence_poses

STAGES = (("silhouettes / capture", ("silhouettes",)),
          ("voxel model (carve + field + contours)", ("carve", "field", "coverage")),
          ("pose estimation (fit)", ("fit",)), ("total", ("total",)))


def _errors(model, poses, truth):
    e = pose_errors(np.asarray(poses), np.asarray(truth), model)
    return np.asarray(e["mean_deg"]), np.asarray(e["tip_mm"])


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


def run_track(model, cams, masks, truth, fs, ts, label):
    frames = [(f"{k:06d}", m) for k, m in enumerate(masks)]
    t0 = time.perf_counter()
    out = track(frames, cams, _start(truth), fs, ts, model=model)
    wall = time.perf_counter() - t0
    poses = np.stack([np.asarray(f.result.pose) for f in out])
    err, tip = _errors(model, poses, truth)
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
    return {"frames": out, "wall_s": wall, "fps": len(out) / wall, "err": err, "tip": tip, "n_reinit": n_re,
            "warm_times": warm, "reasons": reasons}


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
    args = ap.parse_args(argv)

    model = default_hand()
    cams = rig(args.rig)
    P = sequence_poses(args.n, seed=args.seed)
    t0 = time.perf_counter()
    render_silhouettes(model, P[0], cams)
    t_sil = []
    masks = []
    for p in P:
        t1 = time.perf_counter()
        masks.append(render_silhouettes(model, p, cams))
        t_sil.append((time.perf_counter() - t1) * 1000)
    step = np.degrees(np.abs(np.diff(P[:, 6:], axis=0))).max(1)
    print(f"sequence: {args.n} frames, {len(cams)} views, level {args.level} ({512 / 2 ** args.level:g} mm voxels); "
          f"largest finger joint change per frame: median {np.median(step):.1f} deg, max {step.max():.1f} deg; "
          f"wrist drift {np.ptp(P[:, 0:3], 0).max():.0f} mm; silhouettes given (the simulator renders them in "
          f"{np.median(t_sil):.1f} ms, not counted)")

    fs = FitSettings(level=args.level)
    ts = TrackSettings()
    # Warm-up: every path compiles (first-frame solve, warm solve, a re-initialisation).
    t0 = time.perf_counter()
    track([(str(k), masks[k]) for k in (0, 1, 2)], cams, _start(P), fs, ts, model=model)
    track([(str(k), masks[k]) for k in (0, args.n // 3, 1)], cams, _start(P), fs, ts, model=model)
    compile_s = time.perf_counter() - t0
    print(f"compile + warm-up: {compile_s:.1f} s (not in the figures below)")

    runs = {"tracking": run_track(model, cams, masks, P, fs, ts, "tracking")}
    if args.no_prefetch:
        runs["no prefetch"] = run_track(model, cams, masks, P, fs, dataclasses.replace(ts, prefetch=0),
                                        "tracking, no carving thread")
    if args.ablation:
        single = dataclasses.replace(ts, curl=0.0, steps=10)
        run_track(model, cams, masks[:2], P[:2], fs, single, "warm-up single start")
        runs["single start"] = run_track(model, cams, masks, P, fs, single, "single-start tracker (curl 0, 10 steps)")

    # Cold: the full multi-start solve of every k-th frame from flat fingers at the true
    # wrist of the first frame, wrist free (what fitting each frame alone does).
    idx = np.arange(0, args.n, args.cold_every)
    cold_fs = dataclasses.replace(fs, lm=dataclasses.replace(fs.lm, freeze_wrist=False))
    fit_frame(masks[0], cams, _start(P), cold_fs, model=model)  # compile
    cold, cold_t = [], []
    for k in idx:
        r, _ = fit_frame(masks[k], cams, _start(P), cold_fs, model=model)
        cold.append(np.asarray(r.pose))
        cold_t.append(r.time_ms)
    ce, ctip = _errors(model, np.stack(cold), P[idx])
    tr = runs["tracking"]
    te, ttip = tr["err"][idx], tr["tip"][idx]
    print(f"\n== tracking vs cold fitting on the same {len(idx)} frames (every {args.cold_every}th) ==")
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
        doc = {"n": args.n, "level": args.level, "views": len(cams), "compile_s": compile_s,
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
