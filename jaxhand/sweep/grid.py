"""The rows of a sweep grid: their keys (indices into the config's lists), their ids and
canonical order, and the work units a run is cut into.

A *case* is one (pose, views, degradation, start, level); each case is fitted by every
method, one results row per (case, method). This module computes nothing about a row's
values (that is :mod:`jaxhand.sweep.rows`) and knows nothing of files.
"""

from __future__ import annotations

import dataclasses

from .config import SweepConfig

__all__ = ["RowKey", "pose_names", "row_id", "row_index", "enumerate_rows", "WorkUnit", "work_units"]


@dataclasses.dataclass(frozen=True)
class RowKey:
    """Grid coordinates of one results row (indices into the config's lists)."""

    pose: int
    view: int
    deg: int
    start: int
    level: int
    method: int


def pose_names(cfg: SweepConfig) -> list[str]:
    """The poses' names in grid order: the named poses, then ``random-000``, ..."""
    return list(cfg.poses.named) + [f"random-{i:03d}" for i in range(cfg.poses.random)]


def row_id(cfg: SweepConfig, k: RowKey, names=None) -> str:
    """The row's grid coordinates as text, ``p=|v=|d=|s=|L=|m=`` (unique in a grid;
    ``names``: :func:`pose_names` of ``cfg``, passed to save recomputing them)."""
    names = names or pose_names(cfg)
    return (f"p={names[k.pose]}|v={cfg.views[k.view]}|d={cfg.degradations[k.deg].name}|"
            f"s={cfg.starts[k.start].name}|L={cfg.levels[k.level]}|m={cfg.methods[k.method].name}")


def _dims(cfg: SweepConfig) -> tuple[int, ...]:
    return (cfg.n_poses, len(cfg.views), len(cfg.degradations), len(cfg.starts), len(cfg.levels), len(cfg.methods))


def enumerate_rows(cfg: SweepConfig) -> list[RowKey]:
    """Every row of the grid in canonical order (the order of ``results.parquet``):
    pose, views, degradation, start, level, method (the last fastest)."""
    P, V, D, S, L, M = _dims(cfg)
    return [RowKey(p, v, d, s, lv, m)
            for p in range(P) for v in range(V) for d in range(D) for s in range(S) for lv in range(L)
            for m in range(M)]


def row_index(cfg: SweepConfig, k: RowKey) -> int:
    """The row's position in :func:`enumerate_rows`."""
    idx = 0
    for x, n in zip((k.pose, k.view, k.deg, k.start, k.level, k.method), _dims(cfg)):
        idx = idx * n + x
    return idx


@dataclasses.dataclass(frozen=True)
class WorkUnit:
    """A chunk of ``poses`` seen by view set ``view`` under degradation ``deg``: simulated
    once, then carved and fitted for every level, start and method."""

    view: int
    deg: int
    poses: tuple[int, ...]

    def keys(self, cfg: SweepConfig) -> list[RowKey]:
        """The unit's rows (pose, start, level, method order)."""
        return [RowKey(p, self.view, self.deg, s, lv, m) for p in self.poses for s in range(len(cfg.starts))
                for lv in range(len(cfg.levels)) for m in range(len(cfg.methods))]


def work_units(cfg: SweepConfig, batch: int) -> list[WorkUnit]:
    """The grid's work units: per (view set, degradation), the poses in chunks of up to
    ``batch`` (frames of one chunk have the same shapes and may be carved and fitted as
    one batch)."""
    poses = list(range(cfg.n_poses))
    chunks = [tuple(poses[i:i + batch]) for i in range(0, len(poses), batch)]
    return [WorkUnit(v, d, c) for v in range(len(cfg.views)) for d in range(len(cfg.degradations)) for c in chunks]
