"""Shape calibration on simulated hands of other proportions: recovered dimensions and
the later pose error with the calibrated model against the default one.

    python benchmarks/shape.py                 # 0.85x, 1.15x, a 12% longer middle finger, the default
    python benchmarks/shape.py --level 7

Each hand is calibrated from one frame of the open hand (``flat``, wrist free, start at
the scene's base); then the poses ``paper-mp30``, ``point``, ``pinch`` and two natural
random poses of that hand are fitted (``lm``, default settings, wrist known) with the
calibrated model and with the default model. Fingertip errors compare each model's tips
with the true hand's.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from jaxhand.camera import rig
from jaxhand.fit import FitSettings, fit_frame, pose_errors
from jaxhand.fit.shape import ShapeSettings, calibrate_shape
from jaxhand.hand import HandShape, build_hand, default_hand, fingertips
from jaxhand.hand.profile import hand_dims
from jaxhand.sim import base_pose, named_pose, random_poses, render_silhouettes


def long_middle(f=1.12):
    s = HandShape()
    seg = list(s.seg_len)
    seg[1] = tuple(f * x for x in seg[1])
    return build_hand(dataclasses.replace(s, seg_len=tuple(seg)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=8)
    ap.add_argument("--rig", default="4view")
    args = ap.parse_args()
    cams = rig(args.rig)
    hands = {"0.85x": default_hand(scale=0.85), "1.15x": default_hand(scale=1.15),
             "long middle": long_middle(), "default": default_hand()}
    tmpl = default_hand()
    P = [named_pose(p) for p in ("paper-mp30", "point", "pinch")] + list(random_poses(2, seed=7, spread=0.5))
    fs = FitSettings(method="lm", level=args.level)

    def fit_err(model, true, truth):
        res, _ = fit_frame(render_silhouettes(true, truth, cams), cams, base_pose(), fs, model=model)
        p = np.asarray(res.pose)
        tips = np.linalg.norm(np.asarray(fingertips(model, jnp.asarray(p)))
                              - np.asarray(fingertips(true, jnp.asarray(truth))), axis=1).mean()
        return float(pose_errors(p, truth)["mean_deg"]), float(tips)

    print(f"rig {args.rig}, pose fits at level {args.level}; calibration from one open-hand frame")
    print(f"{'hand':12s} {'time':>6s} {'scale':>12s} {'hand len':>9s} {'palm':>7s} "
          f"{'thumb':>7s} {'index':>7s} {'middle':>7s} {'ring':>7s} {'little':>7s} | "
          f"{'calibrated':>17s} | {'default model':>17s}")
    true_scale = {"0.85x": 0.85, "1.15x": 1.15, "long middle": 1.0, "default": 1.0}
    for name, true in hands.items():
        t0 = time.perf_counter()
        res = calibrate_shape([render_silhouettes(true, named_pose("flat"), cams)], cams, base_pose(),
                              settings=ShapeSettings())
        dt = time.perf_counter() - t0
        t, r = hand_dims(true), res.dims
        pct = lambda a, b: f"{100 * (a / b - 1):+6.2f}%"  # noqa: E731
        row = [pct(r["hand_length"], t["hand_length"]), pct(r["palm_length"], t["palm_length"])]
        row += [pct(r["digit"][k], t["digit"][k]) for k in ("thumb", "index", "middle", "ring", "little")]
        cal = np.array([fit_err(res.model, true, q) for q in P])
        dfl = np.array([fit_err(tmpl, true, q) for q in P])
        print(f"{name:12s} {dt:5.1f}s {res.profile.scale:.3f}/{true_scale[name]:.2f} {row[0]:>9s} {row[1]:>7s} "
              + " ".join(f"{x:>7s}" for x in row[2:])
              + f" | {cal[:, 0].mean():5.2f} deg {cal[:, 1].mean():5.1f} mm | {dfl[:, 0].mean():5.2f} deg "
              f"{dfl[:, 1].mean():5.1f} mm", flush=True)
    print("(the first row's time includes the joint solve's compilation; columns: recovered - true, "
          "then mean joint error and mean fingertip error over the 5 poses)")


if __name__ == "__main__":
    main()
