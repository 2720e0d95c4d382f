"""The octree's static shapes: how many GRAY octants each level may hold.

What it holds: :func:`default_capacity`, :func:`resolve_capacity` (the forms a caller may
pass), :data:`HEAD_LEVELS` with :func:`effective_capacity` (the levels carved in one batch
hold every octant) and :func:`suggest_capacity` (the number an overflow error proposes).
What it does not hold: the overflow check itself (:mod:`jaxhand.carve.checks`) or the
carving (:mod:`jaxhand.carve.core`).
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import WORKSPACE_SIZE_MM
from ..errors import CarveError
from .voxels import MAX_LEVEL

__all__ = ["HEAD_LEVELS", "default_capacity", "resolve_capacity", "effective_capacity", "suggest_capacity"]

HEAD_LEVELS = 3
"""Levels ``1..HEAD_LEVELS`` are carved in one batch over every octant of the levels above
(tiny levels cost their fixed per-operation overhead, not arithmetic)."""

_FLOOR = 512  # coarse levels: room for the wide pads of strongly distorted cameras


def default_capacity(level: int, *, size: float = WORKSPACE_SIZE_MM, area_mm2: float = 2.0e5) -> tuple[int, ...]:
    """Default GRAY capacity per level ``0..level-1`` (level ``level`` keeps no GRAY list).

    A GRAY octant straddles the visual hull's surface, so their number grows like the hull's
    area over an octant's face: ``capacity[l] = min(8**l, max(512, ceil(area_mm2 / edge_l**2)))``
    rounded up to a multiple of 64 (the floor leaves coarse levels room for the wide pads
    of strongly distorted cameras). The default ``area_mm2`` is about twice what the
    simulated hand needs in its worst tested poses (6469 GRAY at level 7 of the 512 mm
    cube, capacity 12544; 1315 at level 6, capacity 3136). The last level's work is
    ``8 * capacity[level - 1]`` octants, so this is also what the carve costs.
    """
    if not 1 <= int(level) <= MAX_LEVEL:
        raise CarveError(f"level must be in 1..{MAX_LEVEL}, got {level}")
    caps = [1]
    for lv in range(1, int(level)):
        edge = size / 2 ** lv
        c = max(int(math.ceil(area_mm2 / edge ** 2)), _FLOOR)
        caps.append(min(8 ** lv, -(-c // 64) * 64))
    return tuple(caps)


def resolve_capacity(capacity, level: int, size: float) -> tuple[int, ...]:
    """The ``level`` GRAY capacities (levels ``0..level-1``) from what :func:`jaxhand.carve.carve`
    accepts: None (:func:`default_capacity`), one int (the capacity of level ``level - 1``,
    coarser levels scaled by 1/4 a level with the default's floor of 512), or ``level`` ints
    (level 0 holds the root: 1). Raises :class:`CarveError` for a wrong count or value."""
    if capacity is None:
        return default_capacity(level, size=size)
    if isinstance(capacity, (int, np.integer)):
        caps = [1]
        for lv in range(1, level):
            c = int(math.ceil(int(capacity) / 4 ** (level - 1 - lv)))
            caps.append(min(8 ** lv, c if lv == level - 1 else max(c, _FLOOR)))
        return tuple(caps)
    caps = tuple(int(c) for c in capacity)
    if len(caps) != level:
        raise CarveError(f"capacity: expected {level} numbers (GRAY capacity of levels 0..{level - 1}), "
                         f"got {len(caps)}")
    if caps[0] != 1 or any(c < 1 for c in caps):
        raise CarveError(f"capacity: level 0 holds the root (capacity 1) and every level needs >= 1, got {caps}")
    return caps


def effective_capacity(caps, level: int) -> tuple[int, ...]:
    """``caps`` with the levels of the head (below :data:`HEAD_LEVELS`) at ``8**l``: they
    hold every octant by construction."""
    s = min(HEAD_LEVELS, level)
    return tuple(8 ** lv if lv < s else c for lv, c in enumerate(caps))


def suggest_capacity(need: int, lv: int, level: int) -> int:
    """A single-int ``capacity=`` (the last GRAY level's) that leaves twice the room for
    ``need`` GRAY octants at level ``lv``, coarser levels scaling by 1/4 a level."""
    return int(2 * need * 4 ** (level - 1 - lv))
