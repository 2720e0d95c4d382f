"""Octree shape from silhouette: N calibrated masks -> a voxel model (the paper's section 3).

The workspace is a cube (``center``, edge ``size`` mm; the paper's 512 mm,
:data:`jaxhand.camera.WORKSPACE_SIZE_MM`, by default). Level by level, every GRAY octant is
split into 8 children and each child is projected into every view and classified against
the silhouettes:

* WHITE  - its rectangle holds no hand pixel in some view (carved away);
* BLACK  - its rectangle lies inside the image and holds only hand pixels in every view;
* GRAY   - otherwise; split again at the next level.

The voxel model is BLACK (any level) union GRAY (last level). Octant edge at level ``L`` is
``size / 2**L``: 8 mm at L6, 4 mm at L7, 2 mm at L8 for the 512 mm root. The octree, the
dense JAX reference and the NumPy reference share one octant test (projected corners'
rectangle, widened by a pad, looked up in summed-area tables; why it is conservative:
:mod:`jaxhand.carve.octant`), so the octree equals the dense carve voxel for voxel.

The octree works on static shapes: a fixed capacity of GRAY octants per level (see
:func:`default_capacity`); a level that needs more raises :class:`CarveError` naming the
level, the capacity and the count (never a silent drop). Octants are kept in Morton order
(children follow their parent), so neighbouring octants hit neighbouring table entries.
Summed-area tables are made on the host by OpenCV into an aligned buffer that JAX reads
without a copy; everything after that is one jitted XLA computation per static
configuration (views, image size, level, capacities).

The package, in the order data flows through it:

* :mod:`~jaxhand.carve.voxels` - :class:`VoxelModel`, colours, packed octant codes;
  :mod:`~jaxhand.carve.mesh` - its mesh export;
* :mod:`~jaxhand.carve.capacity` - GRAY capacities per level;
* :mod:`~jaxhand.carve.tables` - summed-area tables (OpenCV, host);
* :mod:`~jaxhand.carve.rig` - stacked cameras, distortion pads, the workspace's rectangle;
* :mod:`~jaxhand.carve.octant` - the octant test (JAX);
* :mod:`~jaxhand.carve.core` - the jitted octree core and its compiler options;
* :mod:`~jaxhand.carve.checks` - input and result checks, :func:`workspace_bounds`;
* :mod:`~jaxhand.carve.api` - :func:`carve`, :func:`carve_with_room`, :func:`carve_batch`,
  :func:`trace_count`;
* :mod:`~jaxhand.carve.dense` - :func:`carve_dense`, :func:`carve_numpy`;
* :mod:`~jaxhand.carve.cli` - the command (``python -m jaxhand.carve``).

This file only re-exports; it holds no code.
"""

from ..errors import CarveError, OctreeOverflowError, SilhouetteError
from .api import carve, carve_batch, carve_complete_to, carve_with_room, trace_count
from .capacity import HEAD_LEVELS, default_capacity, resolve_capacity
from .checks import workspace_bounds
from .cli import main
from .consistency import Consistency, ViewReport, view_consistency
from .dense import carve_dense, carve_numpy
from .octant import CHUNK
from .tables import summed_area_tables
from .voxels import (BLACK, CHILD_BITS, COORD_BITS, GRAY, MAX_LEVEL, UNUSED, WHITE, VoxelModel, pack_codes,
                     unpack_codes)

__all__ = [
    "WHITE",
    "GRAY",
    "BLACK",
    "UNUSED",
    "VoxelModel",
    "carve",
    "carve_with_room",
    "carve_complete_to",
    "carve_batch",
    "carve_dense",
    "carve_numpy",
    "default_capacity",
    "summed_area_tables",
    "workspace_bounds",
    "trace_count",
    "view_consistency",
    "Consistency",
    "ViewReport",
    # also public (used by jaxhand.field, the tests and the CLI)
    "MAX_LEVEL",
    "HEAD_LEVELS",
    "CHUNK",
    "COORD_BITS",
    "CHILD_BITS",
    "pack_codes",
    "unpack_codes",
    "resolve_capacity",
    "main",
    "CarveError",
    "OctreeOverflowError",
    "SilhouetteError",
]
