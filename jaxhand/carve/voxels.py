"""The carved octree as data: :class:`VoxelModel`, the octant colours and the packed octant
codes.

What it holds: the colours (:data:`WHITE`, :data:`GRAY`, :data:`BLACK`, :data:`UNUSED`),
the packing of integer octant coordinates into one int32 (:func:`pack_codes`,
:func:`unpack_codes`, :data:`CHILD_BITS` for the child offsets), per-level colour counts
(:func:`count_colours`) and :class:`VoxelModel` with its host-side readers (occupancy,
centres, bounds, the per-level table, the mesh through :mod:`jaxhand.carve.mesh`).
What it does not hold: how a model is carved (:mod:`jaxhand.carve.core`,
:mod:`jaxhand.carve.api`) or the octant test (:mod:`jaxhand.carve.octant`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CarveError
from ..tracing import is_traced
from .mesh import occupancy_mesh

__all__ = ["WHITE", "GRAY", "BLACK", "UNUSED", "MAX_LEVEL", "COORD_BITS", "CHILD_BITS", "pack_codes",
           "unpack_codes", "count_colours", "VoxelModel"]

WHITE, GRAY, BLACK, UNUSED = 0, 1, 2, -1
"""Octant colours (int8 in :attr:`VoxelModel.colours`): carved away, on the border (split
again), inside every silhouette; UNUSED marks padding and children of non-GRAY parents."""

MAX_LEVEL = 9
"""The finest level :func:`jaxhand.carve.carve` accepts (the codes would allow 10)."""

COORD_BITS = 10
"""Bits per coordinate in a packed octant code ``x | y << 10 | z << 20`` (levels <= 10)."""

CHILD_BITS = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], np.int32)
"""``(8, 3)`` int32: the offset of child ``c`` within its parent, ``((c >> 2) & 1, (c >> 1)
& 1, c & 1)`` along x, y, z; child ``c`` of the octant at ``p`` sits at ``2 p + CHILD_BITS[c]``
one level finer (also the unit cube's 8 corners, in the same order)."""


def pack_codes(xyz):
    """Integer octant coordinates ``(..., 3)`` -> packed codes ``(...)`` ``x | y << 10 |
    z << 20`` (NumPy or JAX, following ``xyz``)."""
    return xyz[..., 0] | (xyz[..., 1] << COORD_BITS) | (xyz[..., 2] << 2 * COORD_BITS)


def unpack_codes(code):
    """Packed octant codes ``(...)`` (as in :attr:`VoxelModel.parents`) -> integer
    coordinates ``(..., 3)`` along x, y, z. NumPy in: NumPy int64 out; otherwise (JAX
    arrays, tracers) ``jax.numpy`` int32, usable inside ``jit``."""
    xp = np if isinstance(code, np.ndarray) else jnp
    m = (1 << COORD_BITS) - 1
    out = xp.stack([code & m, (code >> COORD_BITS) & m, (code >> 2 * COORD_BITS) & m], -1)
    return out.astype(np.int64) if xp is np else out


def count_colours(colours) -> np.ndarray:
    """``(level + 1, 3)`` int64: BLACK, GRAY, WHITE per level from one frame's colour arrays
    (row 0: the root, always GRAY)."""
    rows = [np.array([0, 1, 0], np.int64)]
    for col in colours:
        b = np.bincount(np.asarray(col).reshape(-1).view(np.uint8), minlength=256)  # UNUSED -> 255
        rows.append(np.array([b[BLACK], b[GRAY], b[WHITE]], np.int64))
    return np.stack(rows)


class VoxelModel(eqx.Module):
    """The carved octree and the voxel model it describes.

    Per level ``l = 1..level`` the octree keeps the octants that were tested there (the 8
    children of each GRAY octant of level ``l - 1``), in fixed-capacity arrays:

    * ``parents[l - 1]``: ``(capacity[l - 1],)`` int32 packed codes (``x | y << 10 | z << 20``,
      integer octant coordinates at level ``l - 1``) of the GRAY parents, in Morton order,
      padded with 0;
    * ``colours[l - 1]``: ``(8, capacity[l - 1])`` int8, ``[c, p]`` the colour of child ``c``
      of parent ``p`` (:data:`WHITE`, :data:`GRAY`, :data:`BLACK`; :data:`UNUSED` for padding
      and for parents that are not GRAY). Child ``c`` of parent ``p`` has coordinates
      ``2 p + ((c >> 2) & 1, (c >> 1) & 1, c & 1)``.

    The first levels (up to :data:`jaxhand.carve.HEAD_LEVELS`) are carved in one batch:
    their parent lists hold every octant of the level above (capacity ``8**l``), with the
    children of non-GRAY ones marked UNUSED; the tree is the same as level by level.

    ``counts`` (a property): ``(level + 1, 3)`` the number of BLACK, GRAY, WHITE octants per
    level (row 0 is the root, always GRAY).
    ``origin``: ``(3,)`` the workspace's minimum corner (mm); ``size``: its edge (mm, static).
    Integer voxel ``[i, j, k]`` of the finest level spans ``origin + voxel_size * [i, j, k]``
    to ``+ voxel_size``, along world x, y, z.

    A model from :func:`jaxhand.carve.carve_batch` has a leading frame axis on every array;
    take one frame with :meth:`frame`. Host-side methods (:meth:`occupancy`,
    :meth:`centers`, :meth:`to_trimesh`, :meth:`octants`) work on one frame and return
    NumPy arrays.
    """

    parents: tuple
    colours: tuple
    origin: jax.Array
    size: float = eqx.field(static=True)
    level: int = eqx.field(static=True)
    capacity: tuple = eqx.field(static=True)

    # -- geometry
    @property
    def voxel_size(self) -> float:
        """Edge of a finest-level voxel in mm (``size / 2**level``)."""
        return self.size / 2 ** self.level

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of the dense finest grid, ``(2**level,) * 3``."""
        n = 2 ** self.level
        return (n, n, n)

    @property
    def batch_shape(self) -> tuple:
        return tuple(self.origin.shape[:-1])

    @property
    def counts(self):
        """``(..., level + 1, 3)`` int32: BLACK, GRAY, WHITE octants per level (row 0: the
        root, GRAY). Counted from the colours (NumPy when concrete, JAX under a trace); a
        level's counts are exact even when the next level overflowed."""
        if not is_traced(self.origin) and not self.batch_shape:
            return count_colours(self.colours).astype(np.int32)
        xp = jnp if is_traced(self.origin) else np
        rows = [xp.broadcast_to(xp.asarray([0, 1, 0], xp.int32), (*self.batch_shape, 3))]
        for col in self.colours:
            c = xp.asarray(col)
            rows.append(xp.stack([xp.sum(c == k, axis=(-2, -1)) for k in (BLACK, GRAY, WHITE)], -1).astype(xp.int32))
        return xp.stack(rows, -2)

    def frame(self, b: int) -> "VoxelModel":
        """Frame ``b`` of a batched model (from :func:`jaxhand.carve.carve_batch`)."""
        if not self.batch_shape:
            raise CarveError("frame(): this VoxelModel has no frame axis")
        return jax.tree.map(lambda x: x[b], self)

    def _single(self, what):
        if self.batch_shape:
            raise CarveError(f"{what}: this VoxelModel holds {self.batch_shape[0]} frames; "
                             "take one with vm.frame(b)")

    # -- counts
    @property
    def n_black(self) -> np.ndarray:
        return np.asarray(self.counts[..., 0])

    @property
    def n_gray(self) -> np.ndarray:
        return np.asarray(self.counts[..., 1])

    @property
    def n_white(self) -> np.ndarray:
        return np.asarray(self.counts[..., 2])

    def count_table(self) -> list[dict]:
        """Per level: ``{"level", "edge_mm", "black", "gray", "white", "capacity"}``."""
        self._single("count_table()")
        c = np.asarray(self.counts)
        edge = self.size
        rows = []
        for lv in range(self.level + 1):
            rows.append({"level": lv, "edge_mm": edge / 2 ** lv, "black": int(c[lv, 0]),
                         "gray": int(c[lv, 1]), "white": int(c[lv, 2]),
                         "capacity": self.capacity[lv] if lv < self.level else None})
        return rows

    @property
    def n_occupied(self) -> int:
        """Number of occupied finest voxels (BLACK of every level, expanded, plus GRAY of the
        last level)."""
        self._single("n_occupied")
        return self.n_occupied_at(self.level)

    def n_occupied_at(self, level: int) -> int:
        """:attr:`n_occupied` of this model carved only to ``level`` (0..``self.level``): the
        octree's levels up to ``level`` are those of that carve (the same octants, tested
        the same way), so its count is read here without carving again."""
        self._single("n_occupied_at()")
        if not 0 <= level <= self.level:
            raise CarveError(f"n_occupied_at(level={level}): level must be in 0..{self.level}")
        c = np.asarray(self.counts, dtype=np.int64)
        return int(sum(c[lv, 0] * 8 ** (level - lv) for lv in range(level + 1)) + c[level, 1])

    # -- the octree, level by level
    def octants(self, level: int) -> tuple[np.ndarray, np.ndarray]:
        """The octants tested at ``level`` (1..``self.level``): ``(coords (M, 3) int, colour
        (M,) int8)``, integer coordinates at that level, padding removed."""
        self._single("octants()")
        if not 1 <= level <= self.level:
            raise CarveError(f"octants(level={level}): level must be in 1..{self.level}")
        par = unpack_codes(np.asarray(self.parents[level - 1]))
        col = np.asarray(self.colours[level - 1])  # (8, P)
        coords = (2 * par[None, :, :] + CHILD_BITS[:, None, :]).reshape(-1, 3)
        col = col.reshape(-1)
        keep = col != UNUSED
        return coords[keep], col[keep]

    def occupancy(self, level: int | None = None) -> np.ndarray:
        """Dense finest-level occupancy (BLACK u GRAY), ``bool (2**L, 2**L, 2**L)`` indexed
        ``[i, j, k]`` along world x, y, z from the workspace's minimum corner. ``level``:
        that of this model carved only to ``level`` instead (``2**level`` a side; the
        octree's levels up to it are that carve's, as in :meth:`n_occupied_at`)."""
        self._single("occupancy()")
        level = self.level if level is None else int(level)
        if not 0 <= level <= self.level:
            raise CarveError(f"occupancy(level={level}): level must be in 0..{self.level}")
        parents, colours = jax.device_get((self.parents, self.colours))  # one transfer, not one per level
        occ = np.ones((1, 1, 1), bool) if level == 0 else np.zeros((1, 1, 1), bool)
        for lv in range(1, level + 1):
            occ = occ.repeat(2, 0).repeat(2, 1).repeat(2, 2)
            col = np.asarray(colours[lv - 1])  # (8, P)
            sel = (col == BLACK) | ((col == GRAY) if lv == level else False)
            child, par = np.nonzero(sel)
            c = 2 * unpack_codes(np.asarray(parents[lv - 1])[par]) + CHILD_BITS[child]
            occ[c[:, 0], c[:, 1], c[:, 2]] = True
        return occ

    def indices(self) -> np.ndarray:
        """``(M, 3)`` integer ``[i, j, k]`` of the occupied finest voxels (C order)."""
        return np.argwhere(self.occupancy())

    def centers(self) -> np.ndarray:
        """``(M, 3)`` float32 centres (mm, world) of the occupied finest voxels."""
        ijk = self.indices()
        return (np.asarray(self.origin, np.float64) + (ijk + 0.5) * self.voxel_size).astype(np.float32)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (mm) of the occupied voxels, ``(lo (3,), hi (3,))``; raises
        :class:`CarveError` for an empty model."""
        ijk = self.indices()
        if len(ijk) == 0:
            raise CarveError("bounds(): the voxel model is empty")
        o = np.asarray(self.origin, np.float64)
        return o + ijk.min(0) * self.voxel_size, o + (ijk.max(0) + 1) * self.voxel_size

    def to_trimesh(self, method: str = "boxes"):
        """A ``trimesh.Trimesh`` of the model in world mm: ``"boxes"`` (the exposed faces of
        the occupied voxels, watertight) or ``"marching_cubes"`` (needs scikit-image)."""
        self._single("to_trimesh()")
        return occupancy_mesh(self.occupancy(), np.asarray(self.origin, np.float64), self.voxel_size, method)
