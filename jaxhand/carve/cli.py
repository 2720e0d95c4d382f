"""The command ``python -m jaxhand.carve``: carve a capture's silhouettes, print per-level
counts and times, write the voxel mesh.

What it holds: :func:`main` (argument parsing, the loop over frames, the mesh file) and
:func:`format_table`. What it does not hold: carving (:mod:`jaxhand.carve.api`) or the
capture format (:mod:`jaxhand.capture`).
"""

from __future__ import annotations

import argparse
import sys
import time

from ..camera import WORKSPACE_CENTER, WORKSPACE_SIZE_MM
from ..capture import read_capture
from ..errors import JaxhandError
from ..files import write_bytes_atomic
from .api import carve
from .voxels import VoxelModel

__all__ = ["main", "format_table"]


def format_table(vm: VoxelModel) -> str:
    """The per-level table of :meth:`VoxelModel.count_table` as aligned text."""
    lines = [f"{'level':>5} {'edge mm':>8} {'black':>8} {'gray':>8} {'white':>8} {'capacity':>9}"]
    for r in vm.count_table():
        cap = "" if r["capacity"] is None else str(r["capacity"])
        lines.append(f"{r['level']:>5} {r['edge_mm']:>8g} {r['black']:>8} {r['gray']:>8} {r['white']:>8} {cap:>9}")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jaxhand.carve",
                                description="Carve a capture's silhouettes into a voxel model (octree shape from "
                                            "silhouette), print per-level counts and times, write the voxel mesh.")
    p.add_argument("capture", help="capture folder (cameras.json + one folder of masks per camera)")
    p.add_argument("--level", type=int, default=7,
                   help=f"finest octree level (default 7: {WORKSPACE_SIZE_MM / 2 ** 7:g} mm at {WORKSPACE_SIZE_MM:g} mm)")
    p.add_argument("--frame", default=None, help="frame name (default: the first)")
    p.add_argument("--all", action="store_true", help="carve every frame")
    p.add_argument("--center", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="workspace centre in mm (default: cameras.json's workspace, else 0 0 0)")
    p.add_argument("--size", type=float, default=None,
                   help=f"workspace edge in mm (default: cameras.json's, else {WORKSPACE_SIZE_MM:g})")
    p.add_argument("--capacity", type=int, default=None, help="GRAY capacity of the last split level")
    p.add_argument("--mesh", choices=("boxes", "marching_cubes"), default="boxes")
    p.add_argument("--out", default=None, help="mesh file to write (e.g. voxels.ply)")
    return p


def _out_path(out: str, frame, many: bool) -> str:
    path = out.replace("{frame}", str(frame))
    if many and "{frame}" not in out:
        stem, dot, ext = path.rpartition(".")
        path = f"{stem}_{frame}.{ext}" if dot else f"{path}_{frame}"
    return path


def _carve_frame(cap, fr, a, center, size, many):
    masks = cap.masks(fr)
    t0 = time.perf_counter()
    vm = carve(masks, cap.cameras, level=a.level, center=center, size=size, capacity=a.capacity)
    t1 = time.perf_counter()
    carve(masks, cap.cameras, level=a.level, center=center, size=size, capacity=a.capacity)
    t2 = time.perf_counter()
    print(f"frame {fr}: level {a.level}, voxel {vm.voxel_size:g} mm, {vm.n_occupied} occupied voxels; "
          f"carve {1e3 * (t2 - t1):.2f} ms (first call {1e3 * (t1 - t0):.0f} ms incl. compile)")
    print(format_table(vm))
    if a.out:
        out = _out_path(a.out, fr, many)
        mesh = vm.to_trimesh(a.mesh)
        ext = out.rpartition(".")[2].lower() or "ply"
        write_bytes_atomic(out, mesh.export(file_type=ext))
        print(f"wrote {out} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")


def main(argv=None) -> int:
    """``python -m jaxhand.carve CAPTURE --level 7 --out voxels.ply``: carve one frame (or
    every frame with ``--all``) of a capture folder, print per-level counts and times and
    write the voxel mesh (PLY/OBJ/STL/GLB by extension; ``{frame}`` in ``--out`` is replaced
    by the frame name). Returns the exit status (2 on a jaxhand error)."""
    a = _parser().parse_args(argv)
    try:
        cap = read_capture(a.capture)
        ws = cap.workspace or {}
        center = a.center if a.center is not None else ws.get("center", WORKSPACE_CENTER)
        size = a.size if a.size is not None else ws.get("size", WORKSPACE_SIZE_MM)
        frames = cap.frames if a.all else [a.frame if a.frame is not None else cap.frames[0]]
        for fr in frames:
            _carve_frame(cap, fr, a, center, size, len(frames) > 1)
    except JaxhandError as e:
        print(f"error: {e.for_cli()}", file=sys.stderr)
        return 2
    return 0
