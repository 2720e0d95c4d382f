"""The command line, ``python -m jaxhand.calibrate``: calibrate a rig from
``BOARD_DIR/<camera>/<frame>.png`` and write ``cameras.json`` (optionally a workspace cube
and a comparison with true cameras), or write a synthetic worked example
(``--make-example DIR``).

What it holds: the argument parser and :func:`main`, which turns every
:class:`jaxhand.JaxhandError` into a message and exit status 2. What it does not hold: any
of the work (:mod:`jaxhand.calibrate.rig`, :mod:`~jaxhand.calibrate.compare`,
:mod:`~jaxhand.calibrate.synthetic`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..camera import cameras_from_dicts, cameras_to_dicts
from ..errors import CameraError, JaxhandError
from ..files import read_json, write_json_atomic
from .board import Board
from .compare import axes_meeting_point, compare_cameras
from .rig import calibrate_folder
from .synthetic import make_example

__all__ = ["main"]


def _parser():
    p = argparse.ArgumentParser(prog="python -m jaxhand.calibrate",
                                description="Calibrate a camera rig from checkerboard images "
                                            "(BOARD_DIR/<camera>/<frame>.png) and write cameras.json.")
    p.add_argument("board_dir", nargs="?", help="folder with one sub-folder of board images per camera")
    p.add_argument("--out", help="where to write cameras.json (capture format)")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=float, default=25.0, help="square size in mm (default 25)")
    p.add_argument("--world", default=None,
                   help="world frame: a camera name, or frame:<name> for that frame's board pose "
                        "(default: the board's first pose)")
    p.add_argument("--free-k3", action="store_true", help="also estimate k3 (wide-angle lenses)")
    p.add_argument("--no-refine", action="store_true", help="skip the joint bundle adjustment")
    p.add_argument("--workspace", type=float, metavar="SIZE",
                   help="also write a workspace cube of SIZE mm centred where the optical axes meet")
    p.add_argument("--truth", help="cameras.json to compare with (e.g. the example's true_cameras.json), "
                                   "in the same world frame unless --align")
    p.add_argument("--align", action="store_true",
                   help="with --truth: match the two worlds by a rigid fit of the camera poses first")
    p.add_argument("--make-example", metavar="DIR", help="write synthetic board images of a rig to DIR and exit")
    p.add_argument("--rig", default="4view", help="rig of the example (3view, 4view, ringN; default 4view)")
    p.add_argument("--poses", type=int, default=16, help="board poses in the example (default 16)")
    p.add_argument("--seed", type=int, default=0)
    return p


def _make_example(args, board: Board) -> int:
    paths = make_example(args.make_example, rig_name=args.rig, n_poses=args.poses, board=board, seed=args.seed)
    print(f"wrote board images to {paths['board_dir']} and the true cameras to {paths['true_cameras']}")
    print(f"calibrate them with:\n  python -m jaxhand.calibrate {paths['board_dir']} "
          f"--out {Path(args.make_example) / 'cameras.json'} --board {args.board} --square {args.square:g} "
          f"--truth {paths['true_cameras']}")
    return 0


def _print_comparison(cameras, truth_path, align: bool) -> None:
    true = cameras_from_dicts(read_json(truth_path, what="truth cameras file").get("cameras"), source=truth_path)
    by_name = {c.name: c for c in true}
    missing = [c.name for c in cameras if c.name not in by_name]
    if missing:
        raise CameraError(f"{truth_path}: no camera(s) {missing}")
    cmp = compare_cameras(cameras, [by_name[c.name] for c in cameras], align=align)
    how = "worlds matched by a rigid fit" if align else "same world frame"
    print(f"{'camera':<12} {'focal %':>8} {'pp px':>7} {'rot deg':>8} {'pos mm':>7} {'proj px':>8}"
          f"  (vs {truth_path}, {how}; proj: max over a 200 mm cube where the axes meet)")
    for n, d in cmp.items():
        print(f"{n:<12} {100 * d['focal_rel']:>8.3f} {d['pp_px']:>7.2f} {d['rot_deg']:>8.3f} "
              f"{d['trans_mm']:>7.2f} {d['proj_px']:>8.3f}")


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        board = Board.parse(args.board, args.square)
        if args.make_example:
            return _make_example(args, board)
        if not args.board_dir or not args.out:
            parser.error("BOARD_DIR and --out are required (or use --make-example DIR)")
        res = calibrate_folder(args.board_dir, board, world=args.world, fix_k3=not args.free_k3,
                               refine=not args.no_refine)
        doc = {"units": "mm", "cameras": cameras_to_dicts(res.cameras)}
        if args.workspace is not None:
            if not args.workspace > 0:
                raise CameraError(f"--workspace must be > 0 mm, got {args.workspace}")
            doc["workspace"] = {"center": axes_meeting_point(res.cameras).tolist(), "size": float(args.workspace)}
        write_json_atomic(args.out, doc)
        print(res.report())
        print(f"wrote {args.out}")
        if args.truth:
            _print_comparison(res.cameras, args.truth, args.align)
        return 0
    except JaxhandError as e:
        print(f"error: {e.for_cli()}", file=sys.stderr)
        return 2
