"""Shape calibration: on simulated hands of other proportions (jaxhand's own mesh, scaled
or with a longer finger) and on foreign hands (procedural hands that are not jaxhand's
mesh, and the robot hands of ``robot_hands.py``): recovered dimensions and the later pose
error with the calibrated model against the default one.

    python benchmarks/shape.py                      # both sets
    python benchmarks/shape.py --set own --level 7
    python benchmarks/shape.py --set foreign --seeds 0 1 2 3 --robots inspire_right

Own hands (0.85x, 1.15x, a 12% longer middle finger, the default): each is calibrated
from one frame of the open hand (``flat``, wrist free, start at the scene's base); then the
poses ``paper-mp30``, ``point``, ``pinch`` and two natural random poses of that hand are
fitted (``lm``, default settings, wrist known) with the calibrated model and with the
default model. Fingertip errors compare each model's tips with the true hand's.

Foreign hands (:func:`foreign`): each is calibrated from one open-hand frame
(:func:`jaxhand.sim.base_pose`, wrist free); then the open hand and the poses of
:data:`FOREIGN_POSES` are fitted with ``fit_frame`` (wrist free, ``--level``, start at the
base) with the calibrated and with the default model. Printed per hand: digit lengths
(fingers MP to tip, thumb CM to tip) against the hand's own (%), the knuckle (MP) and thumb
CM positions against the hand's own (mm, world, each model at its fit of the open frame),
and the fingertip error (mm, against the hand's own tips) of every pose fit.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxhand.camera import rig
from jaxhand.fit import FitSettings, LMSettings, fit_frame, pose_errors
from jaxhand.fit.shape import ShapeSettings, calibrate_shape
from jaxhand.hand import FINGERS, HandShape, build_hand, default_hand, fingertips, joint_positions
from jaxhand.hand.profile import hand_dims
from jaxhand.sim import base_pose, named_pose, random_poses, render_silhouettes

sys.path.insert(0, str(Path(__file__).resolve().parent))
import foreign_cases as FC  # noqa: E402
import robot_hands as RH  # noqa: E402

DIGITS = ("thumb",) + FINGERS
#: The later poses of the foreign-hand section (after the open hand).
FOREIGN_POSES = ("paper-mp10", "paper-mp30", "point", "pinch", "random0", "random1")


def long_middle(f=1.12):
    s = HandShape()
    seg = list(s.seg_len)
    seg[1] = tuple(f * x for x in seg[1])
    return build_hand(dataclasses.replace(s, seg_len=tuple(seg)))


def own(args, cams):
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

    print(f"own hands: rig {args.rig}, pose fits at level {args.level} (wrist known); calibration from one "
          "open-hand frame")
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
        row += [pct(r["digit"][k], t["digit"][k]) for k in DIGITS]
        cal = np.array([fit_err(res.model, true, q) for q in P])
        dfl = np.array([fit_err(tmpl, true, q) for q in P])
        print(f"{name:12s} {dt:5.1f}s {res.profile.scale:.3f}/{true_scale[name]:.2f} {row[0]:>9s} {row[1]:>7s} "
              + " ".join(f"{x:>7s}" for x in row[2:])
              + f" | {cal[:, 0].mean():5.2f} deg {cal[:, 1].mean():5.1f} mm | {dfl[:, 0].mean():5.2f} deg "
              f"{dfl[:, 1].mean():5.1f} mm", flush=True)
    print("(the first row's time includes the joint solve's compilation; columns: recovered - true, "
          "then mean joint error and mean fingertip error over the 5 poses)")


# --------------------------------------------------------------------------- foreign hands


def foreign_pose(name: str) -> np.ndarray:
    """A pose of the foreign-hand section at the default base (``random<k>``: the k-th of
    ``random_poses(2, seed=7, spread=0.5)``)."""
    if name == "open":
        return base_pose()
    if name.startswith("random"):
        return random_poses(2, seed=7, spread=0.5)[int(name[6:])].astype(np.float32)
    return named_pose(name)


def _model_joints(model, pose) -> np.ndarray:
    J = np.asarray(joint_positions(model, jnp.asarray(pose, jnp.float32)))
    bn = model.bone_names
    return J[[bn.index(f"{f}_prox") for f in FINGERS] + [bn.index("thumb_cm")]]


def _fit_tips(hand: FC.Foreign, model, fs, poses, masks):
    """Per pose the fitted pose and the fingertip errors (5,) mm of ``model``'s fit."""
    out = []
    for q, m in zip(poses, masks):
        res, _ = fit_frame(m, hand.cams, base_pose(), fs, model=model)
        p = np.asarray(res.pose)
        out.append((p, np.linalg.norm(np.asarray(fingertips(model, jnp.asarray(p))) - hand.tips(q), axis=1)))
    return out


def foreign_case(hand: FC.Foreign, fs, settings=ShapeSettings()) -> dict:
    """Calibrate ``hand`` from its open frame, then fit the open hand and
    :data:`FOREIGN_POSES` with the calibrated and the default model."""
    names = ("open",) + FOREIGN_POSES
    poses = [foreign_pose(n) for n in names]
    masks = [hand.masks(q) for q in poses]
    t0 = time.perf_counter()
    res = calibrate_shape([masks[0]], hand.cams, base_pose(), side=hand.side, settings=settings)
    dt = time.perf_counter() - t0
    out = {"time_s": dt, "profile": res.profile, "names": names}
    if hand.lengths is not None:
        out["lengths_pct"] = {d: 100 * (res.dims["digit"][d] / hand.lengths[d] - 1) for d in DIGITS}
    truth = hand.joints(poses[0])
    if "side" in {f.name for f in dataclasses.fields(fs)}:
        fs = dataclasses.replace(fs, side=hand.side)
    for key, model in (("calibrated", res.model), ("default", default_hand(hand.side))):
        fits = _fit_tips(hand, model, fs, poses, masks)
        out[key] = np.stack([e for _, e in fits])  # (poses, 5)
        if truth is not None:
            out[key + "_joints"] = np.linalg.norm(_model_joints(model, fits[0][0]) - truth, axis=1)
    return out


def _print_case(name, c):
    L = c.get("lengths_pct")
    lens = " ".join(f"{L[d]:+5.1f}" for d in DIGITS) if L else "    (no truth: a robot hand)    "
    print(f"{name:20s} {c['time_s']:5.1f}s  lengths % {lens}")
    for key in ("calibrated", "default"):
        e = c[key]
        j = c.get(key + "_joints")
        jt = ("knuckles mm " + " ".join(f"{x:4.1f}" for x in j[:4]) + f" thumb CM {j[4]:4.1f}") if j is not None else ""
        per = " ".join(f"{n} {e[k].mean():4.1f}" for k, n in enumerate(c["names"]))
        print(f"    {key:10s} tips mean {e.mean():5.1f} mm, later poses {e[1:].mean():5.1f} mm (max {e.max():5.1f}); "
              f"{jt}\n      per pose: {per}")
    p = c["profile"]
    print("    profile: scale {:.3f}, palm width x{:.3f}, knuckles {}, thumb base {}, thumb axes {}".format(
        p.scale, p.palm_width, np.round(p.knuckles(), 1).tolist(), np.round(p.thumb_base(), 1).tolist(),
        np.round(p.thumb_axes(), 1).tolist()), flush=True)


def foreign(args, cams):
    fs = FitSettings(method="lm", level=args.level, lm=LMSettings(freeze_wrist=False))
    names = [f"procedural{s}-{side}" for s in args.seeds for side in args.sides]
    why = RH.available()
    if why is None:
        names += list(args.robots)
    elif args.robots:
        print(f"(robot hands left out: {why})")
    print(f"foreign hands: rig {args.rig}, pose fits at level {args.level} (wrist free, start at the base); "
          "calibration from one open-hand frame")
    rows = {}
    for name in names:
        rows[name] = c = foreign_case(FC.Foreign(name, cams), fs)
        _print_case(name, c)
    proc = [c for n, c in rows.items() if n.startswith("procedural")]
    for key in ("calibrated", "default"):
        if proc:
            e = np.concatenate([c[key][1:] for c in proc])
            print(f"procedural hands, later poses, {key}: fingertips mean {e.mean():.1f} mm, "
                  f"per-fit max {e.mean(axis=1).max():.1f} mm")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", choices=("own", "foreign", "all"), default="all")
    ap.add_argument("--level", type=int, default=None, help="pose fits' octree level (own: 8, foreign: 7)")
    ap.add_argument("--rig", default="4view")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2, 3])
    ap.add_argument("--sides", nargs="*", default=["right"])
    ap.add_argument("--robots", nargs="*", default=["inspire_right", "fourier_right"])
    args = ap.parse_args()
    cams = rig(args.rig)
    if args.set in ("own", "all"):
        own(argparse.Namespace(**{**vars(args), "level": args.level or 8}), cams)
    if args.set in ("foreign", "all"):
        foreign(argparse.Namespace(**{**vars(args), "level": args.level or 7}), cams)


if __name__ == "__main__":
    main()
