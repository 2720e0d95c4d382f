"""Do the views agree? Each view's silhouette against the hull of the others.

A view whose mask disagrees with the others (a calibration or synchronisation error, a mask
of another frame, a wrong key) does two things to the voxel model: it carves away much of the
hull the other views agree on, and its own silhouette is not explained by that hull. For
every view ``v`` this module carves the other views alone (leave one out, at a coarse level)
and measures

* ``explained``: the fraction of ``v``'s mask covered by the projection of the others' hull
  (about 1 for an agreeing view: the hull of any subset of the views contains the hand);
* ``carved``: the fraction of the others' hull that ``v`` carves away (the hull of all views
  against the hull of the others; small for an agreeing view, which trims only the hull's
  excess).

A view is *disagreeing* when its ``explained`` is below ``min_explained`` or its ``carved``
exceeds ``max_carved`` and it is the clear worst; :func:`view_consistency` names it. The
figures are measured on the simulated, foreign and deliberately broken captures of
``tests/test_reliability.py`` (docs/carving.md, "Do the views agree?").

What it holds: :class:`ViewReport`, :class:`Consistency`, :func:`view_consistency`. What it
does not: the fitted model's agreement with each view (:mod:`jaxhand.fit.quality`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ..camera import WORKSPACE_CENTER, WORKSPACE_SIZE_MM, Camera, project_numpy
from ..errors import CarveError
from ..parallel import thread_map
from ..render import rasterize
from .api import carve_complete_to, carve_with_room
from .checks import workspace_bounds
from .rig import rig_setup, stacked_rig
from .mesh import box_faces

__all__ = ["ViewReport", "Consistency", "view_consistency"]


@dataclasses.dataclass(frozen=True)
class ViewReport:
    """One view against the others: ``explained`` (fraction of its mask inside the others'
    projected hull) and ``carved`` (fraction of the others' hull it carves away)."""

    camera: str
    explained: float
    carved: float


@dataclasses.dataclass(frozen=True)
class Consistency:
    """The views' agreement in one frame: a :class:`ViewReport` per view and the names of
    the disagreeing views (``()`` when they agree)."""

    views: tuple
    disagreeing: tuple = ()

    def to_dict(self) -> dict:
        return {"disagreeing": list(self.disagreeing),
                "views": {v.camera: {"explained": round(v.explained, 4), "carved": round(v.carved, 4)}
                          for v in self.views}}


def _hull_image(vm, cam: Camera, step: int, level: int) -> np.ndarray:
    """The projection of a voxel model's occupied voxels at ``level`` (its own or coarser:
    :meth:`VoxelModel.occupancy`) into ``cam`` (every ``step``-th pixel centre), as a bool
    image."""
    h, w = -(-cam.height // step), -(-cam.width // step)
    occ = vm.occupancy(level)
    if not occ.any():
        return np.zeros((h, w), bool)
    verts, faces = box_faces(occ, np.asarray(vm.origin, np.float64), vm.size / 2 ** level)
    uv, z = project_numpy(cam, verts)
    if np.any(z <= 1.0):
        return np.ones((h, w), bool)  # a camera inside the hull sees it everywhere
    return rasterize(uv / step, faces, w, h, cull=False) > 0


def view_consistency(masks, cameras: Sequence[Camera], *, level: int = 6, center=WORKSPACE_CENTER,
                     size: float = WORKSPACE_SIZE_MM, min_explained: float = 0.85, max_carved: float = 0.5,
                     step: int = 2, full=None) -> Consistency:
    """Leave-one-out agreement of every view with the others (see the module): ``masks``
    (N, H, W) {0, 255}, N >= 3 cameras; carving at ``level`` (coarse: the test is of
    agreement, not of detail). Views whose ``explained`` falls below ``min_explained`` or
    whose ``carved`` exceeds ``max_carved`` (with 4 views or more) are named disagreeing, worst first, at most one
    fewer than there are views minus two (two views are needed to carve the others).

    ``full``: the voxel model of all the views, carved at ``level`` or finer in the same
    workspace (a fit's own carve), whose count at ``level`` is read instead of carving
    them again (:meth:`VoxelModel.n_occupied_at`: the same count). Each view is then left
    out by carving every view with its mask made all hand (which carves nothing away:
    the others' hull) through ``full``'s own compiled program, read at ``level``
    (:func:`jaxhand.carve.api.carve_complete_to`): the same reports, and no program of
    the others' shapes to compile; where that overflows before ``level``, the others are
    carved alone as without ``full``."""
    masks = np.asarray(masks)
    n = len(cameras)
    if masks.ndim != 3 or len(masks) != n:
        raise CarveError(f"view_consistency: masks must be (N, H, W) for the {n} cameras, got {masks.shape}")
    if n < 3:
        return Consistency(tuple(ViewReport(c.name, 1.0, 0.0) for c in cameras))
    program = rects = None
    if full is None:
        full = carve_with_room(masks, cameras, level=level, center=center, size=size, allow_empty=True).n_occupied
    else:
        origin, edge = workspace_bounds(center, size)
        if full.level < level or not np.allclose(np.asarray(full.origin), origin) or not np.isclose(full.size, edge):
            raise CarveError(f"view_consistency: full= must be carved at level >= {level} in the same workspace "
                             f"(origin {np.round(origin, 3).tolist()}, size {edge:g} mm); got level {full.level}, "
                             f"origin {np.round(np.asarray(full.origin), 3).tolist()}, size {full.size:g} mm")
        program = full  # its level and capacity: the fit's compiled carve
        rects = rig_setup(stacked_rig(cameras), origin, edge, 1.0, program.level, masks.shape[1],
                          masks.shape[2]).rects  # the workspace's rectangle per view
        full = full.n_occupied_at(level)

    def others_hull(v):
        """The hull of every view but ``v`` (a voxel model to read at ``level``)."""
        if program is not None:
            # View v all hand over the workspace's rectangle (every octant's lies in it; hand
            # pixels outside it would be an error): it carves nothing away.
            one = np.array(masks, copy=True)
            one[v] = 0
            x0, x1, y0, y1 = (int(r[v]) for r in rects[:4])
            one[v, y0:y1, x0:x1] = 1
            try:
                return carve_complete_to(one, cameras, level, level=program.level, center=center, size=size,
                                         capacity=program.capacity)
            except CarveError:  # an overflow before ``level`` (or any refusal): the others alone
                pass
        keep = [u for u in range(n) if u != v]
        # The hull of fewer views can hold far more GRAY octants than the default capacity's
        # hand (front and oblique of a 3-view rig): carved again with more room.
        return carve_with_room(masks[keep], [cameras[u] for u in keep], level=level, center=center, size=size,
                               allow_empty=True)

    def left_out(v):
        vm = others_hull(v)
        m = masks[v][::step, ::step] > 0
        hull = _hull_image(vm, cameras[v], step, level)[: m.shape[0], : m.shape[1]]
        nm = max(int(np.count_nonzero(m)), 1)
        explained = float(np.count_nonzero(m & hull)) / nm
        others = max(vm.n_occupied_at(level), 1)
        return ViewReport(cameras[v].name, explained, float(max(0.0, 1.0 - full / others)))

    # The views side by side on the CPU's threads (each report is what it is alone).
    reports = thread_map(left_out, range(n), key=("view_consistency", level, masks.shape, float(size)))
    # ``carved`` only where the others are three or more: the hull of two views (of a
    # 3-view rig) can be mostly excess, which a third, agreeing view rightly carves away
    # (front and oblique without the top view: 0.81). No measured case was named by it alone.
    bad = [r for r in reports if r.explained < min_explained or (n >= 4 and r.carved > max_carved)]
    bad.sort(key=lambda r: (r.explained, -r.carved))
    return Consistency(tuple(reports), tuple(r.camera for r in bad[: max(0, n - 3) or 1]))
