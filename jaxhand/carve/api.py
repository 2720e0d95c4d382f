"""The public carving functions: :func:`carve` (one frame), :func:`carve_with_room` (the
same, given more room after an octree overflow), :func:`carve_complete_to` (the same, read
only to a coarser level), :func:`carve_batch` (frames of the same shapes, one vmapped
computation), and :func:`trace_count`.

Each checks its inputs with clear errors, makes the summed-area tables on the host, runs
the cached jitted core and checks the result (an overflow names the level and capacity;
never a silent drop). What it does not hold: the checks' wording
(:mod:`jaxhand.carve.checks`), the core (:mod:`jaxhand.carve.core`) or the dense
references (:mod:`jaxhand.carve.dense`).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .. import tracing
from ..errors import CarveError, OctreeOverflowError
from ..camera import WORKSPACE_CENTER, WORKSPACE_SIZE_MM, Camera
from .capacity import effective_capacity, resolve_capacity
from .checks import check_empty, check_inputs, check_result, check_views, workspace_bounds
from .core import carve_core, core_function
from .dense import dense_core
from .rig import Rig, Setup, rig_setup, root_diag, stacked_rig
from .tables import reused_summed_area_tables, summed_area_tables
from .voxels import VoxelModel

__all__ = ["carve", "carve_complete_to", "carve_batch", "trace_count"]

_CORES = {"carve": carve_core.__name__, "dense": dense_core.__name__}


def trace_count(kind: str = "carve") -> int:
    """How many times the jitted core ``kind`` (``"carve"`` or ``"dense"``) was traced,
    from :func:`jaxhand.tracing.trace_count` (traces before its first call in this process
    are not counted: compare two readings). A test uses it to check that carving the same
    shapes twice compiles once."""
    return tracing.trace_count(_CORES[kind])


class _Job(NamedTuple):
    masks: np.ndarray
    cameras: list
    level: int
    origin: np.ndarray
    size: float
    capacity: tuple
    rig: Rig
    setup: Setup


def _prepare(masks, cameras, level, center, size, capacity, pad, batched) -> _Job:
    m, cameras, level, H, W = check_inputs(masks, cameras, level, batched=batched)
    origin, size = workspace_bounds(center, size)
    caps = effective_capacity(resolve_capacity(capacity, level, size), level)
    rig = stacked_rig(cameras)
    return _Job(m, cameras, level, origin, size, caps, rig, rig_setup(rig, origin, size, float(pad), level, H, W))


def _run_core(job: _Job, sat, batched):
    H, W = job.masks.shape[-2:]
    # NumPy arguments go straight in: the aligned table is read in place (no device_put).
    fn = core_function(job.size, job.level, job.capacity, H, W, batched, job.rig.distorted)
    vm, ngray = fn(sat, *job.rig.jax, job.setup.origin32, job.setup.pads)
    return vm, np.asarray(ngray)


def carve(masks, cameras: Sequence[Camera], *, level: int = 7, center=WORKSPACE_CENTER,
          size: float = WORKSPACE_SIZE_MM, capacity=None, pad: float = 1.0, allow_empty: bool = False) -> VoxelModel:
    """Carve a voxel model from one frame's silhouettes.

    ``masks``: ``(N, H, W)`` any numeric/bool dtype, non-zero = hand (NumPy or JAX);
    ``cameras``: the N :class:`Camera` (all ``W x H``); ``level``: finest level 1..9;
    ``center``/``size``: the workspace cube (mm); ``capacity``: GRAY octants per level
    (None: :func:`default_capacity`; an int: the capacity of level ``level - 1``, coarser
    levels scaled by 1/4 a level; or ``level`` ints); ``pad``: widening of each octant's
    rectangle in px (see :mod:`jaxhand.carve.octant`).

    Raises :class:`SilhouetteError` for malformed masks (shape, size, NaN) and for a view
    whose mask is empty (unless ``allow_empty``, which returns an empty model), and
    :class:`CarveError` for an octree overflow (naming the level and capacity), a camera
    that does not see the workspace or has part of it behind, hand pixels outside the
    workspace's projection, and silhouettes with no common volume.
    """
    return _carve_frame(masks, cameras, level, center, size, capacity, pad, allow_empty, level)


def carve_complete_to(masks, cameras: Sequence[Camera], complete: int, *, level: int = 7,
                      center=WORKSPACE_CENTER, size: float = WORKSPACE_SIZE_MM, capacity=None,
                      pad: float = 1.0) -> VoxelModel:
    """:func:`carve` (empty results allowed) for a caller that reads only the octree's
    levels up to ``complete`` (:meth:`VoxelModel.occupancy` and
    :meth:`VoxelModel.n_occupied_at` at that level, which equal a carve to ``complete``):
    an overflow past it is not an error, one at or before it raises as :func:`carve` does.
    Carving to ``level`` with the capacity of another carve of the same shapes runs that
    carve's compiled program (the view check reads level 6 from the fit's level-7 program:
    one program fewer to compile)."""
    if not 1 <= int(complete) <= int(level):
        raise CarveError(f"carve_complete_to: complete must be in 1..{level}, got {complete}")
    return _carve_frame(masks, cameras, level, center, size, capacity, pad, True, int(complete))


def _carve_frame(masks, cameras, level, center, size, capacity, pad, allow_empty, complete) -> VoxelModel:
    job = _prepare(masks, cameras, level, center, size, capacity, pad, batched=False)
    H, W = job.masks.shape[-2:]
    sat = reused_summed_area_tables(job.masks)
    check_empty(sat, job.cameras, allow_empty)
    check_views(root_diag(job.setup.rects, sat, H, W), job.cameras, job.origin, job.size)
    vm, ngray = _run_core(job, sat, batched=False)
    check_result(vm, ngray, complete, job.capacity, job.origin, job.size, allow_empty)
    return vm


#: :func:`carve_with_room`'s retries after an overflow (each leaves twice the room that the
#: overflowing level needed: at most about 8x the default capacity's work with three).
ROOM_RETRIES = 3


def carve_with_room(masks, cameras: Sequence[Camera], *, retries: int = ROOM_RETRIES, **kw) -> VoxelModel:
    """:func:`carve` (``kw``: its keywords), carved again with the capacity an octree
    overflow suggests (:class:`~jaxhand.errors.OctreeOverflowError`), at most ``retries``
    times; the last overflow is raised. For callers that have no capacity to offer their
    user (a fit, the view check): the hull of a few views, or of two nearly parallel ones,
    can hold several times the GRAY octants of the default capacity's hand. A larger
    capacity is a program of its own (compiled once)."""
    for attempt in range(int(retries) + 1):
        try:
            return carve(masks, cameras, **kw)
        except OctreeOverflowError as e:
            if attempt == retries:
                raise
            kw["capacity"] = e.suggested


def carve_batch(masks, cameras: Sequence[Camera], *, level: int = 7, center=WORKSPACE_CENTER,
                size: float = WORKSPACE_SIZE_MM, capacity=None, pad: float = 1.0,
                allow_empty: bool = False) -> VoxelModel:
    """:func:`carve` over frames of the same shapes: ``masks (B, N, H, W)`` -> a VoxelModel
    with a leading frame axis (take one with ``vm.frame(b)``); one vmapped computation.
    Errors name the frame index."""
    job = _prepare(masks, cameras, level, center, size, capacity, pad, batched=True)
    H, W = job.masks.shape[-2:]
    sat = summed_area_tables(job.masks)
    check_empty(sat, job.cameras, allow_empty)
    for b in range(sat.shape[0]):
        check_views(root_diag(job.setup.rects, sat[b], H, W), job.cameras, job.origin, job.size, f"frame {b}: ")
    vm, ngray = _run_core(job, sat, batched=True)
    for b in range(sat.shape[0]):
        check_result(vm.frame(b), ngray[b], job.level, job.capacity, job.origin, job.size, allow_empty,
                     f"frame {b}: ")
    return vm
