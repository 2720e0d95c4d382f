"""The hand-pose simulator: pose sources (the paper's named poses, a natural random
sampler, smooth sequences), silhouette degradations, simulated captures, and
``python -m jaxhand.sim`` which writes one.

The renderers themselves (exact silhouettes, blue-board colour frames) are
:mod:`jaxhand.render`; their names are re-exported here.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Sequence

import cv2
import jax.numpy as jnp
import numpy as np

from .camera import Camera, make_camera, rig
from .capture import write_capture
from .errors import JaxhandError
from .geometry import rotvec_to_matrix
from .hand import DOF_NAMES, TIP_NAMES, HandModel, default_hand, fingertips
from .hand.profile import load_profile
from .poses import POSE_NAMES, base_pose, named_pose, random_poses, sequence_poses
from .render import (BLUE_RGB, SKIN_RGB, project_mesh, rasterize, render_color, render_mesh_color,
                     render_mesh_silhouettes, render_silhouettes, scene_mesh)
from .truth import pose_to_dict

__all__ = ["render_silhouettes", "render_color", "project_mesh", "base_pose", "named_pose",
           "POSE_NAMES", "random_poses", "degrade", "Degradation", "simulate_capture",
           "default_scene", "rasterize", "sequence_poses", "simulate_sequence", "scene_mesh",
           "render_mesh_silhouettes", "render_mesh_color", "make_truth", "BLUE_RGB", "SKIN_RGB"]

# ----------------------------------------------------------------------------------
# degradations


@dataclass(frozen=True)
class Degradation:
    """Silhouette degradations for robustness studies (all off by default).

    ``noise_px``: boundary noise (std of a random displacement of the outline, px);
    ``morph_px``: dilation (> 0) or erosion (< 0) by that many pixels; ``drop_blobs``:
    number of random discs (radius ``blob_px``) removed from the hand; ``calib_deg`` /
    ``calib_mm``: a rotation/translation error applied to each camera used for carving
    (the masks stay true); ``seed``.
    """

    noise_px: float = 0.0
    morph_px: int = 0
    drop_blobs: int = 0
    blob_px: int = 6
    calib_deg: float = 0.0
    calib_mm: float = 0.0
    seed: int = 0


def _displace_outline(m, noise_px: float, rng):
    """The outline of a 0/255 mask moved along its normal by a smooth random displacement
    (std ``noise_px``, clipped to 3 std, correlated over a few px). The mask is the zero
    level set of its signed distance (px, > 0 inside) plus that displacement, so only
    pixels within ``3 * noise_px`` of the outline can change: no specks far from the hand
    (thresholding a blurred mask plus unbounded noise flips background pixels anywhere)."""
    inside = (m > 0).astype(np.uint8)
    d_in = cv2.distanceTransform(inside, cv2.DIST_L2, 5)
    d_out = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
    sd = np.where(inside > 0, d_in - 0.5, 0.5 - d_out)
    nf = cv2.GaussianBlur(rng.normal(0, 1, m.shape).astype(np.float32), (0, 0), 2.0)
    nf = np.clip(nf / max(float(nf.std()), 1e-6), -3.0, 3.0) * noise_px
    return ((sd + nf) > 0).astype(np.uint8) * 255


def degrade(masks: np.ndarray, deg: Degradation, cameras: Sequence[Camera] | None = None):
    """Apply ``deg`` to masks (N, H, W); returns ``(masks, cameras)`` where the cameras are
    perturbed when ``calib_*`` is set (else returned as given)."""
    rng = np.random.default_rng(deg.seed)
    out = []
    for m in np.asarray(masks):
        m = (m > 0).astype(np.uint8) * 255
        if deg.noise_px > 0:
            m = _displace_outline(m, deg.noise_px, rng)
        if deg.morph_px != 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(deg.morph_px) + 1,) * 2)
            m = cv2.dilate(m, k) if deg.morph_px > 0 else cv2.erode(m, k)
        if deg.drop_blobs > 0:
            ys, xs = np.nonzero(m)
            if len(ys):
                for j in rng.integers(0, len(ys), deg.drop_blobs):
                    cv2.circle(m, (int(xs[j]), int(ys[j])), deg.blob_px, 0, -1)
        out.append(m)
    cams = list(cameras) if cameras is not None else None
    if cams is not None and (deg.calib_deg > 0 or deg.calib_mm > 0):
        new = []
        for c in cams:
            dR = np.asarray(rotvec_to_matrix(jnp.asarray(rng.normal(0, math.radians(deg.calib_deg), 3), jnp.float32)))
            R = dR @ np.asarray(c.R, np.float64)
            t = np.asarray(c.t, np.float64) + rng.normal(0, deg.calib_mm, 3)
            U, _, Vt = np.linalg.svd(R)
            new.append(make_camera(np.asarray(c.K), U @ Vt, t, dist=np.asarray(c.dist), name=c.name,
                                   width=c.width, height=c.height))
        cams = new
    return np.stack(out), cams


# ----------------------------------------------------------------------------------
# scenes and captures


def default_scene(rig_name: str = "4view"):
    """``(model, cameras, pose)`` of the built-in default scene: the default right hand
    in the paper's pose ``paper-mp10`` seen by the paper's rig."""
    return default_hand(), rig(rig_name), named_pose("paper-mp10")


def simulate_capture(out_dir, *, pose="paper-mp10", rig_name="4view", color=False, model=None,
                     cameras=None, frame="000000", seed=0, forearm: bool | float = False):
    """Render one frame and write it as a capture folder (masks or colour images, plus
    truth.json). ``forearm``: include the forearm stub (see :func:`scene_mesh`). Returns
    the path."""
    model = model or default_hand()
    cams = cameras if cameras is not None else rig(rig_name)
    p = named_pose(pose) if isinstance(pose, str) else np.asarray(pose, np.float32)
    imgs = (render_color(model, p, cams, seed=seed, forearm=forearm) if color
            else render_silhouettes(model, p, cams, forearm=forearm))
    truth = make_truth(model, p)
    write_capture(out_dir, cams, {frame: imgs}, truth=truth)
    return out_dir


def make_truth(model: HandModel, pose) -> dict:
    """The ``truth.json`` document of one frame: named pose (deg/mm) and fingertips."""
    tips = np.asarray(fingertips(model, jnp.asarray(pose, jnp.float32)), np.float64)
    return {"pose": pose_to_dict(np.asarray(pose, np.float64), DOF_NAMES),
            "pose_units": {"angles": "deg", "lengths": "mm"},
            "fingertips_mm": {n: [round(float(x), 4) for x in tips[i]] for i, n in enumerate(TIP_NAMES)}}


def simulate_sequence(out_dir, n_frames: int = 100, *, rig_name="4view", seed=0, model=None, color=False,
                      forearm: bool | float = False):
    """Write a simulated sequence capture (frames ``000000``.., per-frame truth)."""
    model = model or default_hand()
    cams = rig(rig_name)
    P = sequence_poses(n_frames, seed=seed)
    frames, truth = {}, {}
    for k, p in enumerate(P):
        name = f"{k:06d}"
        frames[name] = (render_color(model, p, cams, seed=seed + k, forearm=forearm) if color
                        else render_silhouettes(model, p, cams, forearm=forearm))
        t = make_truth(model, p)
        truth[name] = {"pose": t["pose"], "fingertips_mm": t["fingertips_mm"]}
    write_capture(out_dir, cams, frames, truth={"pose_units": {"angles": "deg", "lengths": "mm"},
                                                    "frames": truth})
    return out_dir


def _sim_hand(scale, profile):
    """The simulated hand of the CLI: the default, scaled, or a profile's."""
    if scale is not None and profile is not None:
        raise JaxhandError("--scale and --hand: give one (a profile holds its own scale)")
    if profile is not None:
        return load_profile(profile).model()
    if scale is not None:
        if not (0.5 <= scale <= 2.0):
            raise JaxhandError(f"--scale must be in [0.5, 2], got {scale}")
        return default_hand(scale=scale)
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m jaxhand.sim",
                                 description="Render a simulated capture of the hand model.")
    ap.add_argument("--pose", default="paper-mp10",
                    help=f"a named pose ({', '.join(POSE_NAMES)}) or 'random'")
    ap.add_argument("--seed", type=int, default=0, help="seed for --pose random and noise")
    ap.add_argument("--spread", type=float, default=0.5, help="spread of --pose random (0..1)")
    ap.add_argument("--rig", default="4view", help="3view, 4view or ring<N>")
    ap.add_argument("--color", action="store_true", help="write blue-board colour frames instead of masks")
    ap.add_argument("--out", default="out/sim", help="capture folder to write")
    ap.add_argument("--sequence", type=int, default=0, metavar="N",
                    help="write a smooth N-frame motion (open -> fist -> pinch -> ...) instead of one pose")
    ap.add_argument("--forearm", action="store_true",
                    help="render a forearm behind the wrist too, as real silhouettes show it")
    ap.add_argument("--scale", type=float, default=None,
                    help="simulate a hand this many times the default hand's size (e.g. 0.85, 1.15)")
    ap.add_argument("--hand", default=None, metavar="PROFILE",
                    help="simulate the hand of a profile JSON (other proportions; docs/hand_shape.md)")
    args = ap.parse_args(argv)
    try:
        model = _sim_hand(args.scale, args.hand)
    except JaxhandError as e:
        print(f"error: {e.for_cli()}", file=sys.stderr)
        return 2
    if args.sequence:
        try:
            path = simulate_sequence(args.out, args.sequence, rig_name=args.rig, seed=args.seed, color=args.color,
                                     forearm=args.forearm, model=model)
        except JaxhandError as e:
            print(f"error: {e.for_cli()}", file=sys.stderr)
            return 2
        print(f"wrote a {args.sequence}-frame sequence capture {path} (rig {args.rig})")
        return 0
    try:
        pose = random_poses(1, seed=args.seed, spread=args.spread)[0] if args.pose == "random" else args.pose
        path = simulate_capture(args.out, pose=pose, rig_name=args.rig, color=args.color, seed=args.seed,
                                forearm=args.forearm, model=model)
    except JaxhandError as e:
        print(f"error: {e.for_cli()}", file=sys.stderr)
        return 2
    print(f"wrote capture {path} (rig {args.rig}, pose {args.pose}, "
          f"{'colour frames' if args.color else 'masks'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
