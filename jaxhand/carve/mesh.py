"""Meshes of a dense occupancy grid: the watertight surface of the occupied voxels' exposed
faces, or marching cubes (scikit-image, optional).

What it holds: :func:`occupancy_mesh` (what :meth:`jaxhand.carve.VoxelModel.to_trimesh`
calls) and :func:`box_faces` (its boxes as plain arrays, what the view check rasterises).
What it does not hold: the octree or how occupancy is computed
(:mod:`jaxhand.carve.voxels`), or writing files (the CLI, :mod:`jaxhand.carve.cli`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import CarveError

__all__ = ["occupancy_mesh", "box_faces"]

if TYPE_CHECKING:
    import trimesh


def occupancy_mesh(occ: np.ndarray, origin, h: float, method: str = "boxes") -> trimesh.Trimesh:
    """A ``trimesh.Trimesh`` in world mm of ``occ`` (bool ``(I, J, K)``, voxel ``[i, j, k]``
    spanning ``origin + h * [i, j, k]`` to ``+ h``): ``"boxes"`` (the exposed faces of the
    occupied voxels, watertight, outward-facing) or ``"marching_cubes"`` (needs
    scikit-image). An empty grid gives an empty mesh."""
    import trimesh  # noqa: PLC0415 (imported on first use: it brings scipy.spatial, ~0.8 s at start)

    o = np.asarray(origin, np.float64)
    if not occ.any():
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    if method == "marching_cubes":
        try:
            from skimage.measure import marching_cubes  # optional: only this method needs it
        except ImportError:
            raise CarveError("to_trimesh(method='marching_cubes') needs scikit-image; "
                             "use method='boxes'") from None
        verts, faces, _, _ = marching_cubes(np.pad(occ, 1).astype(np.float32), 0.5)
        return trimesh.Trimesh(o + (verts - 0.5) * h, faces[:, ::-1])
    if method != "boxes":
        raise CarveError(f"to_trimesh: unknown method {method!r}; use 'boxes' or 'marching_cubes'")
    return _box_mesh(occ, o, h)


def box_faces(occ: np.ndarray, origin, h: float):
    """The exposed faces of the occupied voxels of ``occ`` (as :func:`occupancy_mesh`'s
    ``"boxes"``) as plain arrays: ``(verts (4F, 3) float64 world mm, faces (2F, 3))``,
    outward-facing, each face's four corners its own (not merged; NumPy only, no trimesh:
    what a rasteriser needs). Only the occupied voxels' bounding box is searched."""
    occ = np.asarray(occ, bool)
    if not occ.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    used = [np.flatnonzero(occ.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    lo = np.array([u[0] for u in used])
    hi = np.array([u[-1] for u in used]) + 1
    p = np.pad(occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1)
    quads = []
    # For each axis and side: faces between an occupied cell and an empty neighbour.
    for ax in range(3):
        for side in (0, 1):
            nb = np.roll(p, -1 if side else 1, axis=ax)
            cells = np.argwhere(p & ~nb) - 1 + lo  # back to unpadded, uncropped indices
            if not len(cells):
                continue
            u, w = [a for a in range(3) if a != ax]
            base = cells.astype(np.float64)
            base[:, ax] += side
            c = np.repeat(base[:, None, :], 4, axis=1)
            c[:, 1, u] += 1
            c[:, 2, u] += 1
            c[:, 2, w] += 1
            c[:, 3, w] += 1
            # Orient outward: the (u, w) winding is right-handed about +ax when side == 1.
            sign = (1 if side else -1) * (1 if (w - u) % 3 == 1 else -1)
            if sign < 0:
                c = c[:, ::-1]
            quads.append(c)
    q = np.concatenate(quads)
    verts = np.asarray(origin, np.float64) + q.reshape(-1, 3) * h
    idx = np.arange(len(q) * 4).reshape(-1, 4)
    return verts, np.concatenate([idx[:, [0, 1, 2]], idx[:, [0, 2, 3]]])


def _box_mesh(occ, origin, h):
    import trimesh  # noqa: PLC0415 (on first use, as above)

    verts, faces = box_faces(occ, origin, h)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh.merge_vertices()
    return mesh
