"""``python -m jaxhand.fit``: fit the hand to a capture (or the built-in default scene).

Examples::

    python -m jaxhand.fit --method lm                      # default scene, paper rig & pose
    python -m jaxhand.fit --method paper --level 8
    python -m jaxhand.fit --capture out/sim --out out/fit --save-mesh --overlay

(The command line only: flags to settings, the data source, the per-frame, tracking and
shape-calibration runs, and the result files. The fitting itself is
:func:`jaxhand.fit.fit_frame`, :func:`jaxhand.fit.track.track` and
:func:`jaxhand.fit.shape.calibrate_shape`.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from tqdm import tqdm

from ..capture import read_capture
from ..config import load_config
from ..errors import JaxhandError
from ..field import MIN_NEAR
from ..files import writable_folder, write_json_atomic
from ..hand import default_hand, export_mesh, mirror_hand
from ..hand.profile import load_profile, save_profile
from ..sim import base_pose, default_scene, named_pose, render_silhouettes
from ..truth import pose_from_dict
from ..viz import save_overlay
from .api import check_drop_views, fit_frame, hands_for
from .init import locate
from .quality import assess
from .report import Truth as _Truth, error_summary, print_row as _print_row, result_doc as _result_doc
from .result import pose_errors
from .settings import MAX_CONTOUR_STRIDE, METHODS, OBJECTIVES, SEGMENT_MODES, SIDES, TrackSettings
from .shape import ShapeSettings, calibrate_from_starts, describe, unknown_base_starts
from .track import track


def _parse(argv):
    ap = argparse.ArgumentParser(prog="python -m jaxhand.fit", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--method", choices=METHODS, default=None, help="fitting method (default: config, lm)")
    ap.add_argument("--objective", choices=OBJECTIVES, default=None,
                    help="lm residuals: 'paper' (outside penalty only) or 'full' (default)")
    ap.add_argument("--level", type=int, default=None, help="octree level (default 7: 4 mm voxels)")
    ap.add_argument("--field-level", type=int, default=None,
                    help="distance field level (default: the octree level, at most 8 = 2 mm cells; "
                    "7 builds a level 8 model's field ~3x faster at 4 mm)")
    ap.add_argument("--field-near", type=int, default=None,
                    help="cells a side of the field's full-resolution grid, at most (default 128: level 8's "
                    "192-cell crop is a 128-cell near grid and the crop at 4 mm; 192 keeps one grid, ~3x slower)")
    ap.add_argument("--config", default=None, help="a TOML config (configs/default.toml is the default)")
    ap.add_argument("--capture", default=None, help="capture folder (masks or blue-board colour images); "
                    "omitted: the built-in default scene")
    ap.add_argument("--frames", default=None, help="comma-separated frame names or a range a:b (default all)")
    ap.add_argument("--out", default="out/fit", help="output folder (default out/fit)")
    ap.add_argument("--init", default=None, help="start pose JSON ({'pose': {DOF: value}} in deg/mm)")
    ap.add_argument("--iterations", type=int, default=None, help="iteration cap of the method")
    ap.add_argument("--free-wrist", action="store_true", help="fit the wrist's 6 DOF too (default on "
                    "captures without --init; off on the default scene, where the base is known)")
    ap.add_argument("--side", choices=SIDES, default=None,
                    help="the hand's side: right, left, or auto (fit both, keep the one whose silhouettes "
                    "agree better with the masks). Default: the --hand profile's side; else auto on captures "
                    "without --init, right otherwise")
    ap.add_argument("--drop-view", action="append", default=[], metavar="CAMERA",
                    help="leave this camera out of the fit (repeat for more)")
    ap.add_argument("--drop-disagreeing", action="store_true",
                    help="leave out the views that disagree with the others (the check before every fit)")
    ap.add_argument("--no-view-check", action="store_true",
                    help="skip the check that the views agree with each other (faster; a disagreeing view is then "
                    "found only by the fitted model's per-view IoU)")
    ap.add_argument("--save-mesh", action="store_true", help="write the fitted hand as <frame>.ply")
    ap.add_argument("--overlay", action="store_true", help="write <frame>_overlay.png (model outline over each view)")
    ap.add_argument("--track", action="store_true", help="fit the frames in order, each warm-started "
                    "from the previous one (see jaxhand.fit.track)")
    ap.add_argument("--smooth", type=float, default=TrackSettings().smooth,
                    help="--track: temporal smoothness weight (per deg)")
    ap.add_argument("--contour-stride", type=int, default=TrackSettings().contour_stride,
                    help=f"--track: a tracked frame's coverage term uses every k-th contour sample "
                         f"(1-{MAX_CONTOUR_STRIDE}; 2: faster tracked frames, slightly less accurate on foreign hands; "
                         "docs/tracking.md)")
    ap.add_argument("--hand", default=None, metavar="PROFILE",
                    help="fit with the hand of a profile JSON (written by --calibrate-shape; docs/hand_shape.md)")
    ap.add_argument("--calibrate-shape", action="store_true",
                    help="estimate the hand's dimensions from the frames (an open hand) jointly with their poses "
                    "and write <out>/hand_profile.json (see jaxhand.fit.shape)")
    ap.add_argument("--segments", choices=SEGMENT_MODES, default="digit",
                    help="--calibrate-shape: one length per digit (open hands) or per bone (bent fingers too)")
    ap.add_argument("--calibrate-frames", type=int, default=1, metavar="K",
                    help="--track --calibrate-shape: calibrate on the first K tracked frames whose fit is an open "
                    "hand, then track on with that profile (default 1)")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def _frames(names, spec):
    """The frames ``--frames`` names: all, ``a:b`` (a Python slice of the frame list), or a
    comma-separated list of names; an empty selection is an error."""
    names = list(names)
    if not spec:
        return names
    if ":" in spec and "," not in spec:
        parts = spec.split(":")
        try:
            if len(parts) != 2:
                raise ValueError
            a, b = (int(p) if p.strip() else None for p in parts)
        except ValueError:
            raise JaxhandError(f"--frames {spec!r}: a range is two whole numbers a:b (either may be left out, "
                               f"e.g. 0:10 or 5:); the capture has {len(names)} frame(s)") from None
        out = names[a:b]
        if not out:
            raise JaxhandError(f"--frames {spec!r} selects no frame: the capture has {len(names)} frame(s), "
                               f"indices 0..{len(names) - 1}")
        return out
    want = [s.strip() for s in spec.split(",") if s.strip()]
    if not want:
        raise JaxhandError(f"--frames {spec!r} names no frame")
    missing = [w for w in want if w not in names]
    if missing:
        raise JaxhandError(f"--frames: unknown frame(s) {missing}; the capture has {names[:8]}"
                           + ("..." if len(names) > 8 else ""))
    return want


def _check_flags(args):
    """Every numeric flag in range and the output folder writable, before any work (a
    compile or a fit) starts: 0 is an error where it is not a valid value, never "not
    given"."""
    for flag, v, lo, hi in (("--level", args.level, 1, 9), ("--field-level", args.field_level, 1, 9),
                            ("--iterations", args.iterations, 1, None),
                            ("--field-near", args.field_near, MIN_NEAR, None)):
        if v is not None and (v < lo or (hi is not None and v > hi)):
            raise JaxhandError(f"{flag} {v}: must be {lo}..{hi}" if hi else f"{flag} {v}: must be >= {lo}")
    if args.level is not None and args.field_level is not None and args.field_level > args.level:
        raise JaxhandError(f"--field-level {args.field_level} is finer than --level {args.level}: the field "
                           "is built from the octree, so its level can be at most the octree's")
    if args.smooth < 0:
        raise JaxhandError(f"--smooth {args.smooth}: must be >= 0")
    if not 1 <= args.contour_stride <= MAX_CONTOUR_STRIDE:
        raise JaxhandError(f"--contour-stride {args.contour_stride}: must be in 1..{MAX_CONTOUR_STRIDE}")
    writable_folder(args.out, "--out")


class _Job(NamedTuple):
    """What a run works on: the hand, the cameras, the frame names, ``load(frame) ->
    (masks, _Truth or None, silhouettes ms)``, the start pose (``None``: per frame), the
    settings, the output folder and whether the hand base is known (the wrist frozen)."""

    model: object
    cams: list
    frames: list
    load: Callable
    init: object
    fs: object
    out: Path
    known_base: bool


def main(argv=None) -> int:
    args = _parse(argv)
    try:
        return _run(args)
    except JaxhandError as e:
        print(f"error: {e.for_cli()}", file=sys.stderr)
        return 2


def _run(args) -> int:
    _check_flags(args)
    init = _read_init(args.init)
    cfg = load_config(args.config)
    fs = _fit_settings(args, cfg.fit)
    model = load_profile(args.hand).model() if args.hand else default_hand()
    # The side: as asked; else a profile's own; else found (both fitted) where nothing is known.
    side = args.side or (None if args.hand else ("auto" if args.capture and args.init is None else fs.side))
    fs = dataclasses.replace(fs, side=side, drop_views=tuple(args.drop_view),
                             drop_disagreeing=args.drop_disagreeing or fs.drop_disagreeing,
                             check_views=fs.check_views and not args.no_view_check)
    out = Path(args.out)
    if args.capture:
        model, cams, frames, load, known_base, source, fs = _capture_source(args, model, fs)
    else:
        model, cams, frames, load, known_base, source = _scene_source(args, cfg)
    check_drop_views(args.drop_view, [c.name for c in cams])
    fs = dataclasses.replace(fs, paper=dataclasses.replace(fs.paper, freeze_wrist=known_base),
                             lm=dataclasses.replace(fs.lm, freeze_wrist=known_base))
    if not args.quiet:
        print(f"jaxhand.fit: {source}; method {fs.method}"
              f"{' (' + fs.lm.objective + ' objective)' if fs.method == 'lm' else ''}, level {fs.level} "
              f"({fs.size / 2 ** fs.level:g} mm voxels), {len(cams)} views, {len(frames)} frame(s), "
              f"{'both sides tried' if fs.side == 'auto' else (fs.side or model.side) + ' hand'}")
    job = _Job(model, cams, frames, load, init, fs, out, known_base)
    if args.calibrate_shape:
        return _run_calibrate(args, job)
    if args.track:
        return _run_track(args, job)
    return _run_frames(args, job)


def _fit_settings(args, fs):
    """The config's fit settings with the command line's overrides."""
    if args.method:
        fs = dataclasses.replace(fs, method=args.method)
    if args.level is not None:
        fs = dataclasses.replace(fs, level=args.level)
    if args.field_level is not None:
        fs = dataclasses.replace(fs, field_level=args.field_level)
    if args.field_near is not None:
        fs = dataclasses.replace(fs, field_near=args.field_near)
    if args.objective:
        fs = dataclasses.replace(fs, lm=dataclasses.replace(fs.lm, objective=args.objective))
    if args.iterations is not None:
        fs = dataclasses.replace(fs, paper=dataclasses.replace(fs.paper, max_iter=args.iterations),
                                 lm=dataclasses.replace(fs.lm, max_steps=args.iterations))
    return fs


def _capture_source(args, model, fs):
    """A capture folder: its cameras, frames, loader and workspace."""
    cap = read_capture(args.capture)
    frames = _frames(cap.frames, args.frames)
    if cap.workspace:
        fs = dataclasses.replace(fs, center=tuple(cap.workspace.get("center", fs.center)),
                                 size=float(cap.workspace.get("size", fs.size)))

    def load(fr):
        t0 = time.perf_counter()
        m = cap.masks(fr)
        t = None
        if cap.truth is not None:
            pose, tips = cap.truth_pose(fr), cap.truth_fingertips(fr)
            t = _Truth(pose, tips) if pose is not None or tips is not None else None
        return m, t, (time.perf_counter() - t0) * 1000.0

    known_base = args.init is not None and not args.free_wrist
    return model, cap.cameras, frames, load, known_base, f"capture {args.capture}", fs


def _scene_source(args, cfg):
    """The built-in scene, rendered in memory (the "silhouettes" stage: the simulator)."""
    model, cams, truth = default_scene(cfg.scene_rig)
    if cfg.scene_pose != "paper-mp10":
        truth = named_pose(cfg.scene_pose)
    render_silhouettes(model, truth, cams)  # compile the renderer's skinning once

    def load(fr):
        t0 = time.perf_counter()
        m = render_silhouettes(model, truth, cams)
        return m, _Truth(truth), (time.perf_counter() - t0) * 1000.0

    source = f"built-in scene (pose {cfg.scene_pose}, rig {cfg.scene_rig})"
    return model, cams, ["default"], load, not args.free_wrist, source


def _read_init(path):
    """The ``--init`` pose (31,) or ``None``."""
    if not path:
        return None
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise JaxhandError(f"--init {path}: cannot read pose JSON: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("pose", doc), dict):
        raise JaxhandError(f"--init {path}: expected a JSON object {{\"pose\": {{DOF name: value}}}} (degrees, "
                           f"mm; as a result file holds it), got a {type(doc).__name__}")
    return pose_from_dict(doc.get("pose", doc), where=f"--init {path}: pose")


def _start_pose(args, job: _Job, masks):
    """A run's start: ``(hand model, pose)``: ``--init``, else the scene's known base,
    else found from the frame (:func:`jaxhand.fit.init.locate`: the hand base, and the side
    when it is ``auto``)."""
    if job.init is not None:
        return hands_for(job.fs, job.model)[0], job.init
    if not args.capture:
        return hands_for(job.fs, job.model)[0], base_pose()
    best = locate(masks, job.cams, job.fs, hands_for(job.fs, job.model))[0]
    return best.model, best.pose


def _run_frames(args, job: _Job) -> int:
    model, cams, fs, out = job.model, job.cams, job.fs, job.out
    bar = tqdm(total=len(job.frames), unit="frame") if len(job.frames) > 3 and not args.quiet else None
    rows = []
    for fr in job.frames:
        masks, truth, t_sil = job.load(fr)
        # The start: --init or the scene's base; on a capture without --init fit_frame finds it.
        start = job.init if job.init is not None else (None if args.capture else base_pose())
        if not rows:
            # Warm-up: the first call compiles; report steady-state times, compile apart.
            t0 = time.perf_counter()
            fit_frame(masks, cams, start, fs, model=model)
            compile_s = time.perf_counter() - t0
        res, vm = fit_frame(masks, cams, start, fs, model=model, time_silhouettes_ms=t_sil)
        hand = model if res.side == model.side else mirror_hand(model)
        doc = _result_doc(hand, res, truth, fr, fs)
        write_json_atomic(out / f"{fr}.json", doc)
        if args.save_mesh:
            export_mesh(hand, np.asarray(res.pose), out / f"{fr}.ply")
        if args.overlay:
            save_overlay(out / f"{fr}_overlay.png", hand, np.asarray(res.pose), masks, cams)
        rows.append(doc)
        if bar is not None:
            bar.update(1)
        elif not args.quiet:
            _print_row(doc)
    if bar is not None:
        bar.close()
        if not args.quiet:
            for d in rows:
                _print_row(d)
    if not args.quiet:
        print(f"first frame with compilation: {compile_s:.1f} s (times above are after warm-up)")
        if line := error_summary(rows):
            print(line)
        print(f"wrote {len(rows)} result file(s) to {out}/")
        bad = [d["frame"] for d in rows if d["quality"]["flag"] != "good"]
        if bad:
            print(f"{len(bad)} frame(s) not explained well (quality doubtful or failed): {bad[:10]}")
    return 0 if all(d["ok"] and d["quality"]["flag"] != "failed" for d in rows) else 1


def _run_track(args, job: _Job) -> int:
    model, fs, frames = job.model, job.fs, job.frames
    truths, masks = {}, {}

    def gen():
        for fr in frames:
            m, t, t_sil = job.load(fr)
            truths[fr], masks[fr] = t, m
            yield fr, m, t_sil

    model, init = _start_pose(args, job, job.load(frames[0])[0] if args.capture else None)
    bar = None if args.quiet else tqdm(total=len(frames), unit="frame")
    stamps = []

    def on_frame(f):
        stamps.append(time.perf_counter())
        if bar is not None:
            bar.update(1)

    # As for single frames: the wrist is fitted unless --init gives a known base (and no
    # --free-wrist); a hand that moves needs --free-wrist.
    ts = TrackSettings(smooth=args.smooth, free_wrist=not job.known_base, contour_stride=args.contour_stride,
                       calibrate_frames=args.calibrate_frames if args.calibrate_shape else 0)
    results = track(gen(), job.cams, init, fs, ts, model=model, on_frame=on_frame,
                    shape_settings=ShapeSettings(segments=args.segments))
    if bar is not None:
        bar.close()
    shape = next((f.shape for f in results if f.shape is not None), None)
    docs = []
    for f in results:
        mdl = shape.model if f.calibrated_on else model  # the frames after the calibration: its hand
        # The quality report, after the run (its rendering is not part of the tracking rate).
        q = assess(mdl, np.asarray(f.result.pose), masks.pop(f.name), job.cams, ok=bool(f.result.ok),
                   thresholds=fs.quality)
        doc = _result_doc(mdl, dataclasses.replace(f.result, quality=q), truths.get(f.name), f.name, fs)
        doc["reinitialised"] = f.reinitialised
        doc["lost_reason"] = f.reason
        doc["calibrated_on"] = list(f.calibrated_on)
        docs.append(doc)
        write_json_atomic(job.out / f"{f.name}.json", doc)
    if not args.quiet:
        n_re = sum(f.reinitialised for f in results)
        if len(stamps) > 2:
            fps = (len(stamps) - 2) / (stamps[-1] - stamps[1])
            rate = f"{fps:.1f} frames/s after the first two (which compile)"
        else:
            rate = "too few frames for a rate"
        print(f"tracked {len(results)} frames: {rate}, {n_re} (re)initialisation(s)")
        if line := error_summary(docs):
            print(line)
        print(f"wrote {len(results)} result file(s) to {job.out}/")
    if args.calibrate_shape:
        return _write_tracked_profile(args, job, shape, results)
    return 0 if all(f.result.ok for f in results) else 1


def _write_tracked_profile(args, job: _Job, shape, results) -> int:
    """``--track --calibrate-shape``: write the profile calibrated inside tracking."""
    if shape is None:
        n = sum(1 for f in results if f.result.ok)
        print(f"error: --calibrate-shape: fewer than {args.calibrate_frames} tracked frame(s) were an open hand "
              f"({n} fitted); no profile written", file=sys.stderr)
        return 1
    path = save_profile(job.out / "hand_profile.json", shape.profile)
    if not args.quiet:
        print(f"calibrated on frame(s) {', '.join(shape.profile.calibration['frame_names'])}; the later frames "
              "were tracked with that hand:")
        for line in describe(shape):
            print("  " + line)
        print(f"wrote {path} (fit with it: --hand {path})")
    return 0 if all(f.result.ok for f in results) else 1


def _run_calibrate(args, job: _Job) -> int:
    if args.track:  # calibration inside tracking
        return _run_track(args, job)
    masks, truths = [], []
    for fr in job.frames:
        m, t, _ = job.load(fr)
        masks.append(m)
        truths.append(t)
    if args.capture and job.init is None:
        # The base unknown: from the frames' fits and from their located starts, the profile
        # that explains the silhouettes better (the two fail on different hands:
        # docs/foreign_hands.md).
        candidates = unknown_base_starts(masks, job.cams, job.fs, job.model)
    else:
        starts = [_start_pose(args, job, m) for m in masks]
        candidates = [(starts[-1][0].side, np.stack([p for _, p in starts]))]
    res = calibrate_from_starts(masks, job.cams, candidates, fit_settings=job.fs, center=job.fs.center,
                                settings=ShapeSettings(segments=args.segments, free_wrist=not job.known_base),
                                notes={"capture": str(args.capture or "built-in scene"),
                                       "frame_names": list(job.frames)})
    path = save_profile(job.out / "hand_profile.json", res.profile)
    if not args.quiet:
        for line in describe(res):
            print("  " + line)
        for fr, t, p in zip(job.frames, truths, res.poses):
            if t is not None and t.pose is not None:
                e = pose_errors(p, t.pose)
                print(f"  {fr}: pose error mean {float(e['mean_deg']):.2f} deg, max {float(e['max_deg']):.2f} deg")
        print(f"wrote {path} (fit with it: --hand {path})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
