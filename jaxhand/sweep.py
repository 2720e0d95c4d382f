"""Sweeps: simulate -> carve -> fit over a grid of poses x views x degradations x starts x
octree levels x methods, one results row per (case, method).

    python -m jaxhand.sweep --config configs/sweep_small.toml --out runs/small
    python -m jaxhand.sweep --config configs/sweep_small.toml --out runs/small --set levels=[5,6]
    python -m jaxhand.sweep --plot runs/small/results.parquet --out runs/small/figures
    python -m jaxhand.sweep --merge runs/small

**The grid** (:class:`SweepConfig`, read from TOML by :func:`load_sweep_config`): poses
(named and/or ``random`` natural poses with a seed and spread), view sets (rig names),
silhouette degradations, start poses, octree levels, methods (``paper``, ``lm`` and its
objective variants). A *case* is one (pose, views, degradation, start, level); each case
is fitted by every method.

**Execution.** Frames are simulated and degraded once per (pose, views, degradation),
carved once per level and start (the field's crop centred on the start pose's hand, as
``fit_frame``) and fitted by every method. Frames of the same shapes go
in chunks of ``run.batch``; per stage the chunk is either looped (one jitted call per
frame) or batched (``carve_batch``; :func:`jaxhand.fit.fit_batch`, a ``vmap`` of the fit,
sharded over the local devices with ``jax.sharding``). ``auto`` picks by backend, from
``benchmarks/sweep.py``: on a CPU a loop (the vmapped solve and ``carve_batch`` were
slower there, see docs/sweeps.md), on an accelerator the batch.

Several processes (``--num-processes``, ``jax.distributed.initialize``) split the work
units (chunks) round-robin; each writes its own row log; the last one to finish (or
``--merge``) merges them.

**Results** live in the ``--out`` folder: ``sweep.json`` (the config and its hash),
``rows/*.arrows`` (append-only Arrow IPC logs, one per process run, a record batch per
fitted chunk, fsynced), and, when the grid is complete, ``results.parquet`` (sorted in grid
order, written to a temporary name and renamed) and ``summary.md``/``summary.csv``.
Rerunning the same command resumes: finished rows are read back from the logs and not
recomputed; a truncated last batch of a killed run is ignored (and recomputed). A changed
config is refused (``--restart`` discards the old rows). Columns: :data:`COLUMNS`.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import functools
import hashlib
import json
import os
import sys
import time
import tomllib
import uuid
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .errors import ConfigError, JaxhandError

__all__ = [
    "PoseSpec", "DegradationSpec", "StartSpec", "MethodSpec", "RunOptions", "SweepConfig",
    "load_sweep_config", "sweep_config_from_dict", "apply_overrides", "config_identity",
    "config_hash", "enumerate_rows", "run_sweep", "merge_results", "read_rows", "summary_table",
    "format_summary", "choose_execution", "COLUMNS", "SweepRefused", "main",
]

# --------------------------------------------------------------------------- config


class SweepRefused(ConfigError):
    """A sweep folder holds results of a different config (resume refused)."""


@dataclasses.dataclass(frozen=True)
class PoseSpec:
    """Ground-truth poses: the ``named`` ones (``jaxhand.sim.POSE_NAMES``) then ``random``
    natural poses from ``jaxhand.sim.random_poses(random, seed=seed, spread=spread)``
    (named ``random-000``, ...)."""

    named: tuple = ("paper-mp10",)
    random: int = 0
    seed: int = 0
    spread: float = 0.5

    def __post_init__(self):
        from .sim import POSE_NAMES
        bad = [n for n in self.named if n not in POSE_NAMES]
        if bad:
            raise ConfigError(f"[poses] named: unknown pose(s) {bad}; expected some of {list(POSE_NAMES)}")
        if self.random < 0:
            raise ConfigError(f"[poses] random must be >= 0, got {self.random}")
        if not (0.0 <= self.spread <= 1.0):
            raise ConfigError(f"[poses] spread must be in [0, 1], got {self.spread}")
        if not self.named and self.random == 0:
            raise ConfigError("[poses]: no poses (set named = [...] and/or random = N)")


@dataclasses.dataclass(frozen=True)
class DegradationSpec:
    """One silhouette degradation (``jaxhand.sim.Degradation``): ``noise_px`` outline
    noise, ``morph_px`` dilation (> 0) / erosion (< 0), ``drop_blobs`` discs of
    ``blob_px`` removed, ``calib_deg``/``calib_mm`` camera error. The mask noise is drawn
    per pose (seed ``[seed, pose_index]``); the camera error once per degradation (one
    miscalibrated rig for every frame)."""

    name: str = "clean"
    noise_px: float = 0.0
    morph_px: int = 0
    drop_blobs: int = 0
    blob_px: int = 6
    calib_deg: float = 0.0
    calib_mm: float = 0.0
    seed: int = 0

    @property
    def is_clean(self) -> bool:
        return (self.noise_px == 0 and self.morph_px == 0 and self.drop_blobs == 0
                and self.calib_deg == 0 and self.calib_mm == 0)


_START_KINDS = ("flat", "truth", "named")


@dataclasses.dataclass(frozen=True)
class StartSpec:
    """A start pose per case. ``kind``: ``"flat"`` (the truth's wrist, all finger DOFs 0:
    the paper's simulator start), ``"truth"`` (the truth itself), ``"named"`` (the finger
    DOFs of ``pose``, the truth's wrist); then ``perturb_deg``: every finger DOF moved by
    ``U(-perturb_deg, perturb_deg)`` (seed ``[seed, pose_index]``), clipped to the joint
    limits."""

    name: str = "flat"
    kind: str = "flat"
    pose: str = ""
    perturb_deg: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.kind not in _START_KINDS:
            raise ConfigError(f"[[starts]] {self.name!r}: kind must be one of {_START_KINDS}, got {self.kind!r}")
        if self.kind == "named":
            from .sim import POSE_NAMES
            if self.pose not in POSE_NAMES:
                raise ConfigError(f"[[starts]] {self.name!r}: pose {self.pose!r} is not one of {list(POSE_NAMES)}")
        if self.perturb_deg < 0:
            raise ConfigError(f"[[starts]] {self.name!r}: perturb_deg must be >= 0")


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """A fitting method of the grid: ``method`` (``paper`` or ``lm``) with its settings
    (``PaperSettings`` / ``LMSettings``; the lm ``objective`` is one of them)."""

    name: str
    method: str
    paper: Any = None
    lm: Any = None

    def __post_init__(self):
        if self.method not in ("paper", "lm"):
            raise ConfigError(f"[[methods]] {self.name!r}: method must be 'paper' or 'lm', got {self.method!r}")

    @property
    def objective(self) -> str:
        return self.lm.objective if self.method == "lm" else ""

    @property
    def settings(self):
        return self.paper if self.method == "paper" else self.lm


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How a sweep runs (not part of its identity: a sweep may resume with other options).

    ``batch``: frames per chunk (``0`` = auto: 1 on a CPU, 64 on an accelerator);
    ``carve``: ``"loop"``, ``"batch"`` (``carve_batch``) or ``"auto"``; ``fit``: ``"loop"``,
    ``"vmap"`` or ``"auto"``; ``devices``: local devices the vmapped fit is sharded over
    (0 = all); ``progress``: a tqdm bar on stderr."""

    batch: int = 0
    carve: str = "auto"
    fit: str = "auto"
    devices: int = 0
    progress: bool = True

    def __post_init__(self):
        if self.carve not in ("auto", "loop", "batch"):
            raise ConfigError(f"[run] carve must be 'auto', 'loop' or 'batch', got {self.carve!r}")
        if self.fit not in ("auto", "loop", "vmap"):
            raise ConfigError(f"[run] fit must be 'auto', 'loop' or 'vmap', got {self.fit!r}")
        if self.batch < 0 or self.devices < 0:
            raise ConfigError("[run] batch and devices must be >= 0")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A sweep grid. ``levels``: octree levels; ``views``: rig names (``3view``, ``4view``,
    ``ringN``); ``center``/``size``: the workspace cube (mm); ``store_trace_dof``: keep the
    per-DOF error per iteration (``trace_err_dof_deg``, 25 floats an iteration)."""

    name: str = "sweep"
    poses: PoseSpec = PoseSpec()
    views: tuple = ("4view",)
    degradations: tuple = (DegradationSpec(),)
    starts: tuple = (StartSpec(),)
    levels: tuple = (7,)
    methods: tuple = ()
    center: tuple = (0.0, 0.0, 0.0)
    size: float = 512.0
    store_trace_dof: bool = True
    run: RunOptions = RunOptions()

    def __post_init__(self):
        if not self.methods:
            object.__setattr__(self, "methods", _default_methods())
        for what, items in (("levels", self.levels), ("views", self.views), ("degradations", self.degradations),
                            ("starts", self.starts), ("methods", self.methods)):
            if not items:
                raise ConfigError(f"sweep config: {what} is empty")
        for lv in self.levels:
            if not (1 <= int(lv) <= 9) or int(lv) != lv:
                raise ConfigError(f"sweep config: levels must be integers in 1..9, got {lv}")
        for what, items in (("levels", self.levels), ("views", self.views),
                            ("degradations", [d.name for d in self.degradations]),
                            ("starts", [s.name for s in self.starts]), ("methods", [m.name for m in self.methods])):
            dup = sorted({x for x in items if list(items).count(x) > 1})
            if dup:
                raise ConfigError(f"sweep config: duplicate {what} {dup}")
        for v in self.views:
            _rig(v)  # raises for an unknown rig

    @property
    def n_cases(self) -> int:
        return (self.n_poses * len(self.views) * len(self.degradations) * len(self.starts) * len(self.levels))

    @property
    def n_poses(self) -> int:
        return len(self.poses.named) + self.poses.random

    @property
    def n_rows(self) -> int:
        return self.n_cases * len(self.methods)


@functools.lru_cache(maxsize=32)
def _rig(name):
    from .camera import rig
    try:
        return tuple(rig(name))
    except JaxhandError as e:
        raise ConfigError(f"sweep config: views: {e}") from None


def _default_methods(paper=None, lm=None):
    from .fit.common import LMSettings, PaperSettings
    paper = paper or PaperSettings()
    lm = lm or LMSettings()
    return (MethodSpec("paper", "paper", paper, lm), MethodSpec("lm", "lm", paper, lm))


def _check_keys(table: dict, allowed, where: str):
    for k in table:
        if k not in allowed:
            close = difflib.get_close_matches(k, list(allowed), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{where}: unknown key {k!r}{hint} (allowed: {sorted(allowed)})")


def _build(cls, table: dict, where: str, **extra):
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    _check_keys(table, names - set(extra), where)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in table.items():
        if isinstance(v, list):
            v = tuple(v)
        elif isinstance(defaults.get(k), float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)  # 1 and 1.0 are the same setting (and hash alike)
        kw[k] = v
    kw.update(extra)
    try:
        return cls(**kw)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    except (TypeError, ValueError, JaxhandError) as e:
        raise ConfigError(f"{where}: {e}") from None


def _method_from(item, i, paper_base, lm_base, where):
    from .fit.common import LMSettings, PaperSettings
    if isinstance(item, str):
        # "paper", "lm", "lm-paper" / "lm-full" (lm with that objective).
        if item == "paper":
            return MethodSpec("paper", "paper", paper_base, lm_base)
        if item == "lm":
            return MethodSpec("lm", "lm", paper_base, lm_base)
        if item.startswith("lm-"):
            obj = item[3:]
            lm = _build(LMSettings, {**dataclasses.asdict(lm_base), "objective": obj}, f"{where} {item!r}")
            return MethodSpec(item, "lm", paper_base, lm)
        raise ConfigError(f"{where}: unknown method {item!r}; expected 'paper', 'lm', 'lm-paper', 'lm-full' "
                          "or a table {name, method, paper = {...}, lm = {...}}")
    if not isinstance(item, dict):
        raise ConfigError(f"{where}[{i}]: expected a method name or a table")
    _check_keys(item, {"name", "method", "paper", "lm"}, f"{where}[{i}]")
    if "method" not in item:
        raise ConfigError(f"{where}[{i}]: missing key 'method' ('paper' or 'lm')")
    name = item.get("name", item["method"])
    paper = _build(PaperSettings, {**dataclasses.asdict(paper_base), **item.get("paper", {})},
                   f"{where} {name!r} paper")
    lm = _build(LMSettings, {**dataclasses.asdict(lm_base), **item.get("lm", {})}, f"{where} {name!r} lm")
    return MethodSpec(str(name), item["method"], paper, lm)


_TOP = {"name", "poses", "views", "degradations", "starts", "levels", "methods", "center", "size",
        "store_trace_dof", "run", "paper", "lm"}


def sweep_config_from_dict(doc: dict, where: str = "sweep config") -> SweepConfig:
    """Build a :class:`SweepConfig` from a parsed TOML document (see configs/sweep_*.toml).

    ``[paper]``/``[lm]`` give every method's base settings; ``methods`` is a list of names
    (``"paper"``, ``"lm"``, ``"lm-paper"``, ``"lm-full"``) or of tables
    ``{name, method, paper = {...}, lm = {...}}`` that override the base."""
    from .fit.common import LMSettings, PaperSettings
    _check_keys(doc, _TOP, where)
    paper = _build(PaperSettings, doc.get("paper", {}), f"{where} [paper]")
    lm = _build(LMSettings, doc.get("lm", {}), f"{where} [lm]")
    methods = tuple(_method_from(m, i, paper, lm, f"{where} methods")
                    for i, m in enumerate(doc.get("methods", ["paper", "lm"])))
    poses = _build(PoseSpec, doc.get("poses", {}), f"{where} [poses]")
    degs = tuple(_build(DegradationSpec, d, f"{where} [[degradations]][{i}]")
                 for i, d in enumerate(doc.get("degradations", [{}])))
    starts = tuple(_build(StartSpec, s, f"{where} [[starts]][{i}]") for i, s in enumerate(doc.get("starts", [{}])))
    run = _build(RunOptions, doc.get("run", {}), f"{where} [run]")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in doc.items()
          if k in ("name", "views", "levels", "center", "size", "store_trace_dof")}
    if isinstance(kw.get("views"), str):
        kw["views"] = (kw["views"],)
    if isinstance(kw.get("levels"), int):
        kw["levels"] = (kw["levels"],)
    try:
        return SweepConfig(poses=poses, degradations=degs, starts=starts, methods=methods, run=run, **kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare string


def apply_overrides(doc: dict, sets: Sequence[str]) -> dict:
    """Apply ``key=value`` overrides (dotted keys, TOML values: ``levels=[5,6]``,
    ``poses.random=8``, ``run.batch=8``, ``lm.max_steps=10``) to a parsed document."""
    doc = json.loads(json.dumps(doc))
    for s in sets:
        if "=" not in s:
            raise ConfigError(f"--set {s!r}: expected key=value (e.g. levels=[5,6])")
        key, val = s.split("=", 1)
        parts = key.strip().split(".")
        d = doc
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ConfigError(f"--set {s!r}: {p!r} is not a table")
        d[parts[-1]] = _parse_value(val.strip())
    return doc


def load_sweep_config(path=None, sets: Sequence[str] = ()) -> SweepConfig:
    """Read a sweep TOML (``None``: an empty document, i.e. the defaults) and apply the
    ``--set`` overrides."""
    doc = {}
    if path is not None:
        from .io import read_toml

        doc = read_toml(path, what="sweep config")
    return sweep_config_from_dict(apply_overrides(doc, sets), f"sweep config {path or '(defaults)'}")


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_plain(x) for x in obj]
    return obj


def config_identity(cfg: SweepConfig) -> dict:
    """What a sweep's results depend on: the config without its name and
    :class:`RunOptions`."""
    d = _plain(cfg)
    d.pop("run")
    d.pop("name")
    for m in d["methods"]:  # a method depends on its own settings only
        m.pop("lm" if m["method"] == "paper" else "paper")
    return d


def config_hash(cfg: SweepConfig) -> str:
    return hashlib.sha256(json.dumps(config_identity(cfg), sort_keys=True).encode()).hexdigest()[:16]


def _diff(a, b, path=""):
    """Human-readable differences between two identity dicts."""
    out = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a:
                out.append(f"{path}{k}: (absent) -> {json.dumps(b[k])}")
            elif k not in b:
                out.append(f"{path}{k}: {json.dumps(a[k])} -> (absent)")
            else:
                out += _diff(a[k], b[k], f"{path}{k}.")
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and a != b:
        for i, (x, y) in enumerate(zip(a, b)):
            out += _diff(x, y, f"{path.rstrip('.')}[{i}].")
    elif a != b:
        out.append(f"{path.rstrip('.')}: {json.dumps(a)} -> {json.dumps(b)}")
    return out


# --------------------------------------------------------------------------- the grid


@dataclasses.dataclass(frozen=True)
class RowKey:
    """Grid coordinates of one results row (indices into the config's lists)."""

    pose: int
    view: int
    deg: int
    start: int
    level: int
    method: int


def _pose_names(cfg: SweepConfig) -> list[str]:
    return list(cfg.poses.named) + [f"random-{i:03d}" for i in range(cfg.poses.random)]


def row_id(cfg: SweepConfig, k: RowKey, names=None) -> str:
    names = names or _pose_names(cfg)
    return (f"p={names[k.pose]}|v={cfg.views[k.view]}|d={cfg.degradations[k.deg].name}|"
            f"s={cfg.starts[k.start].name}|L={cfg.levels[k.level]}|m={cfg.methods[k.method].name}")


def enumerate_rows(cfg: SweepConfig) -> list[RowKey]:
    """Every row of the grid in canonical order (the order of ``results.parquet``):
    pose, views, degradation, start, level, method (the last fastest)."""
    return [RowKey(p, v, d, s, l, m)
            for p in range(cfg.n_poses) for v in range(len(cfg.views)) for d in range(len(cfg.degradations))
            for s in range(len(cfg.starts)) for l in range(len(cfg.levels)) for m in range(len(cfg.methods))]


def _row_index(cfg: SweepConfig, k: RowKey) -> int:
    dims = (cfg.n_poses, len(cfg.views), len(cfg.degradations), len(cfg.starts), len(cfg.levels), len(cfg.methods))
    idx = 0
    for x, n in zip((k.pose, k.view, k.deg, k.start, k.level, k.method), dims):
        idx = idx * n + x
    return idx


def _work_units(cfg: SweepConfig, batch: int) -> list[tuple[int, int, tuple[int, ...]]]:
    """Work units ``(view, degradation, pose chunk)``: a chunk of up to ``batch`` poses is
    simulated once and carved / fitted for every level, method and start."""
    poses = list(range(cfg.n_poses))
    chunks = [tuple(poses[i:i + batch]) for i in range(0, len(poses), batch)]
    return [(v, d, c) for v in range(len(cfg.views)) for d in range(len(cfg.degradations)) for c in chunks]


# --------------------------------------------------------------------------- columns

# (name, type, doc). Poses are stored as 31 values in DOF_NAMES order: the three wrist
# translations in mm, every other DOF in degrees.
_COLS = [
    ("row_id", "str", "grid coordinates as text: p=|v=|d=|s=|L=|m= (unique)"),
    ("row_index", "i64", "position in the canonical grid order (results are sorted by it)"),
    ("pose", "str", "ground-truth pose name (named pose or random-NNN)"),
    ("pose_index", "i32", "index of the pose in the config's pose list"),
    ("views", "str", "view set (rig name)"),
    ("n_views", "i32", "number of cameras"),
    ("degradation", "str", "degradation name"),
    ("noise_px", "f32", "outline noise (px)"),
    ("morph_px", "i32", "dilation > 0 / erosion < 0 (px)"),
    ("drop_blobs", "i32", "discs removed from each mask"),
    ("calib_deg", "f32", "camera rotation error std (deg)"),
    ("calib_mm", "f32", "camera translation error std (mm)"),
    ("start", "str", "start-pose name"),
    ("start_perturb_deg", "f32", "start perturbation half-range per finger DOF (deg)"),
    ("level", "i32", "octree level"),
    ("voxel_mm", "f32", "finest octant edge (mm) = size / 2**level"),
    ("method", "str", "method name in the config"),
    ("solver", "str", "'paper' (literal force/torque step) or 'lm' (Levenberg-Marquardt)"),
    ("objective", "str", "lm objective ('paper' or 'full'); '' for the paper method"),
    ("truth_pose", "list", "ground-truth pose (31 values, DOF_NAMES order; wrist_t* mm, the rest deg)"),
    ("start_pose", "list", "start pose (31; mm / deg)"),
    ("fit_pose", "list", "fitted pose (31; mm / deg); NaN when a stage failed"),
    ("err_dof_deg", "list", "absolute error per finger DOF (25 values, DOF_NAMES[6:], deg)"),
    ("err_mean_deg", "f32", "mean absolute finger-DOF error (deg)"),
    ("err_max_deg", "f32", "largest finger-DOF error (deg)"),
    ("tip_mm", "f32", "mean fingertip distance to the truth (mm)"),
    ("start_err_mean_deg", "f32", "mean finger-DOF error of the start pose (deg)"),
    ("inside_rate", "f32", "final fraction of surface vertices inside the voxel model"),
    ("iterations", "i32", "iterations the method ran"),
    ("ok", "bool", "the method ended cleanly (no NaN; converged or at the cap; no stage error)"),
    ("status", "str", "'converged', 'max_iter', 'nan', or 'error' (a stage failed: see error)"),
    ("error", "str", "the exception of the failed stage (simulate / carve / field), else ''"),
    ("n_voxels", "i64", "occupied finest voxels of the carved model"),
    ("t_sim_ms", "f32", "simulate + degrade, per frame (ms; shared by the frame's levels, methods, starts)"),
    ("t_carve_ms", "f32", "carving, per frame and start (ms; shared by the frame's methods)"),
    ("t_field_ms", "f32", "distance field, per frame (ms; shared likewise)"),
    ("t_fit_ms", "f32", "the fit, per frame (ms; a batched call's time divided by its frames)"),
    ("t_total_ms", "f32", "t_sim + t_carve + t_field + t_fit (ms): what one fitted frame costs"),
    ("t_compile_ms", "f32", "compile time this row's first use of a program cost (kept out of the t_* above)"),
    ("batch_size", "i32", "frames per fit call (1 = loop; padded batch size when vmapped)"),
    ("n_devices", "i32", "devices the fit batch was sharded over"),
    ("backend", "str", "JAX backend (cpu, gpu, ...)"),
    ("process", "i32", "index of the process that computed the row"),
    ("trace_err_mean_deg", "list", "mean finger-DOF error per iteration (T values; empty when a stage failed)"),
    ("trace_err_max_deg", "list", "largest finger-DOF error per iteration"),
    ("trace_tip_mm", "list", "mean fingertip error per iteration (mm)"),
    ("trace_inside", "list", "inside rate per iteration (the paper's Fig. 14)"),
    ("trace_cost", "list", "the method's cost per iteration"),
    ("trace_err_dof_deg", "list2", "per-DOF error per iteration (T x 25, deg); null unless store_trace_dof"),
]

#: The results columns, ``{name: description}`` (one row per (case, method)).
COLUMNS = {n: d for n, _, d in _COLS}


@functools.lru_cache(maxsize=1)
def _schema():
    import pyarrow as pa
    from .hand import DOF_NAMES
    lst = pa.list_(pa.float32())
    types = {"str": pa.string(), "i32": pa.int32(), "i64": pa.int64(), "f32": pa.float32(),
             "bool": pa.bool_(), "list": lst, "list2": pa.list_(lst)}
    meta = {"jaxhand.dof_names": json.dumps(list(DOF_NAMES)),
            "jaxhand.pose_units": "wrist_tx/ty/tz mm, every other DOF deg",
            "jaxhand.columns": json.dumps(COLUMNS)}
    return pa.schema([pa.field(n, types[t]) for n, t, _ in _COLS], metadata=meta)


# --------------------------------------------------------------------------- execution policy


def choose_execution(run: RunOptions, backend: str | None = None) -> tuple[int, str, str, int]:
    """Resolve ``auto`` in :class:`RunOptions`: ``(batch, carve_mode, fit_mode, n_devices)``.

    On the CPU (measured by ``benchmarks/sweep.py`` on 2 cores, docs/sweeps.md) a per-frame
    loop beat both ``carve_batch`` and the vmapped fit, so ``auto`` loops with chunks of 1;
    on an accelerator it batches 64 frames and shards the fit over every local device."""
    import jax
    backend = backend or jax.default_backend()
    accel = backend != "cpu"
    n_dev = run.devices or len(jax.local_devices())
    n_dev = min(n_dev, len(jax.local_devices()))
    fit = run.fit if run.fit != "auto" else ("vmap" if accel else "loop")
    carve = run.carve if run.carve != "auto" else ("batch" if accel else "loop")
    batch = run.batch or (64 if accel or fit == "vmap" else 1)
    if fit == "loop":
        n_dev = 1
    return batch, carve, fit, n_dev


# --------------------------------------------------------------------------- row logs


class _RowLog:
    """An append-only Arrow IPC stream: one record batch per :meth:`append`, flushed and
    fsynced, so a killed run leaves every finished batch readable (a torn last batch is
    detected and skipped by :func:`read_rows`)."""

    def __init__(self, path: Path):
        import pyarrow as pa
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "xb")
        self._w = pa.ipc.new_stream(self._f, _schema())
        self._sync()
        self.n = 0

    def _sync(self):
        self._f.flush()
        os.fsync(self._f.fileno())

    def append(self, rows: list[dict]):
        import pyarrow as pa
        if not rows:
            return
        self._w.write_batch(pa.RecordBatch.from_pylist(rows, schema=_schema()))
        self._sync()
        self.n += len(rows)

    def close(self):
        try:
            self._w.close()
            self._sync()
        finally:
            self._f.close()


def _read_log(path: Path):
    """The record batches of one log that read back whole; ``(batches, torn)``."""
    import pyarrow as pa
    data = path.read_bytes()
    batches, torn = [], False
    try:
        reader = pa.ipc.open_stream(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError, EOFError):
        return [], bool(data)
    while True:
        try:
            b = reader.read_next_batch()
            b.validate(full=True)
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError, EOFError, ValueError):
            torn = True
            break
        batches.append(b)
    return batches, torn


def read_rows(out_dir, *, warn=True):
    """All rows logged under ``out_dir/rows`` as a ``pyarrow.Table`` (duplicates of a row
    id, e.g. from two processes or an interrupted merge, keep the first)."""
    import pyarrow as pa
    out_dir = Path(out_dir)
    batches = []
    for p in sorted((out_dir / "rows").glob("*.arrows")):
        b, torn = _read_log(p)
        if torn and warn:
            print(f"note: {p} ends in a torn batch (a killed run); its finished batches are kept", file=sys.stderr)
        batches += b
    tab = pa.Table.from_batches(batches, schema=_schema()) if batches else _schema().empty_table()
    if tab.num_rows:
        ids = tab.column("row_id").to_pylist()
        seen, keep = set(), []
        for i, r in enumerate(ids):
            if r not in seen:
                seen.add(r)
                keep.append(i)
        if len(keep) < len(ids):
            tab = tab.take(pa.array(keep))
    return tab


def _write_parquet_atomic(path: Path, table):
    import pyarrow.parquet as pq
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# --------------------------------------------------------------------------- the sweep folder


def _code_version() -> str:
    from . import __version__
    return __version__


def _prepare_out(cfg: SweepConfig, out: Path, restart: bool):
    from .io import write_json_atomic
    out.mkdir(parents=True, exist_ok=True)
    meta = out / "sweep.json"
    ident = config_identity(cfg)
    h = config_hash(cfg)
    if meta.exists() and not restart:
        old = json.loads(meta.read_text())
        if old.get("hash") != h:
            diff = _diff(old.get("config", {}), ident)
            shown = "\n  ".join(diff[:12]) + ("\n  ..." if len(diff) > 12 else "")
            raise SweepRefused(
                f"{out} holds results of a different sweep config (hash {old.get('hash')} != {h}); "
                f"refusing to resume into it. Changes:\n  {shown}\n"
                "Use a new --out folder, or --restart to discard the old results.")
        return old
    if restart:
        for p in list((out / "rows").glob("*.arrows")) + [out / "results.parquet", out / "summary.md",
                                                           out / "summary.csv"]:
            if p.exists():
                p.unlink()
        for p in out.glob("done-*.json"):
            p.unlink()
    doc = {"name": cfg.name, "hash": h, "config": ident, "jaxhand_version": _code_version(), "n_rows": cfg.n_rows,
           "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json_atomic(meta, doc)
    return doc


def _load_out_config(out: Path) -> SweepConfig:
    meta = out / "sweep.json"
    if not meta.exists():
        raise ConfigError(f"{out}: no sweep.json (not a sweep folder)")
    doc = json.loads(meta.read_text())
    return _config_from_identity(dict(doc["config"], name=doc.get("name", "sweep")))


def _config_from_identity(d: dict) -> SweepConfig:
    from .fit.common import LMSettings, PaperSettings
    t = lambda x: tuple(x) if isinstance(x, list) else x  # noqa: E731
    mk = lambda cls, dd: cls(**{k: t(v) for k, v in dd.items()})  # noqa: E731
    methods = tuple(MethodSpec(m["name"], m["method"], mk(PaperSettings, m.get("paper", {})),
                               mk(LMSettings, m.get("lm", {}))) for m in d["methods"])
    return SweepConfig(name=d.get("name", "sweep"), poses=mk(PoseSpec, d["poses"]), views=tuple(d["views"]),
                       degradations=tuple(mk(DegradationSpec, x) for x in d["degradations"]),
                       starts=tuple(mk(StartSpec, x) for x in d["starts"]), levels=tuple(d["levels"]),
                       methods=methods, center=tuple(d["center"]), size=d["size"],
                       store_trace_dof=d["store_trace_dof"])


# --------------------------------------------------------------------------- stages


class _Ctx:
    """Per-sweep state: the model, truth poses, cameras per (views, degradation)."""

    def __init__(self, cfg: SweepConfig, model=None):
        from .hand import default_hand
        from .sim import named_pose, random_poses
        self.cfg = cfg
        self.model = model or default_hand()
        named = [named_pose(n) for n in cfg.poses.named]
        rnd = list(random_poses(cfg.poses.random, seed=cfg.poses.seed, spread=cfg.poses.spread,
                                model=self.model)) if cfg.poses.random else []
        self.truth = np.stack(named + rnd).astype(np.float32)
        self.names = _pose_names(cfg)
        self._cams = {}

    def cameras(self, v: int, d: int):
        key = (v, d)
        if key not in self._cams:
            from .sim import Degradation, degrade
            cams = list(_rig(self.cfg.views[v]))
            dg = self.cfg.degradations[d]
            if dg.calib_deg > 0 or dg.calib_mm > 0:
                one = np.zeros((1, cams[0].height, cams[0].width), np.uint8)
                _, cams = degrade(one, Degradation(calib_deg=dg.calib_deg, calib_mm=dg.calib_mm, seed=dg.seed), cams)
            self._cams[key] = cams
        return self._cams[key]

    def simulate(self, p: int, v: int, d: int):
        """True cameras' masks of pose ``p``, degraded (calibration error excluded)."""
        from .sim import Degradation, degrade, render_silhouettes
        masks = render_silhouettes(self.model, self.truth[p], list(_rig(self.cfg.views[v])))
        dg = self.cfg.degradations[d]
        if not dg.is_clean and (dg.noise_px or dg.morph_px or dg.drop_blobs):
            seed = int(np.random.SeedSequence([dg.seed, p]).generate_state(1)[0])
            masks, _ = degrade(masks, Degradation(noise_px=dg.noise_px, morph_px=dg.morph_px,
                                                  drop_blobs=dg.drop_blobs, blob_px=dg.blob_px, seed=seed))
        return masks

    def start_pose(self, p: int, s: int) -> np.ndarray:
        from .sim import named_pose
        st = self.cfg.starts[s]
        truth = self.truth[p]
        if st.kind == "truth":
            x = truth.copy()
        else:
            x = truth.copy()
            x[6:] = 0.0 if st.kind == "flat" else named_pose(st.pose)[6:]
        if st.perturb_deg > 0:
            rng = np.random.default_rng([st.seed, p])
            x[6:] += np.radians(rng.uniform(-st.perturb_deg, st.perturb_deg, x.size - 6))
            lo, hi = np.asarray(self.model.lower), np.asarray(self.model.upper)
            x[6:] = np.clip(x[6:], lo[6:], hi[6:])
        return x.astype(np.float32)


def _ms(t0):
    return (time.perf_counter() - t0) * 1e3


def _block(x):
    import jax
    return jax.block_until_ready(x)


class _Warm:
    """Compile time kept out of the stage timings: the first call of each program (key)
    runs once untimed, and its excess over the timed call is reported (``t_compile_ms``)
    on the first row that used it."""

    def __init__(self):
        self.seen = set()
        self.total_ms = 0.0

    def timed(self, key, fn):
        """``(result, ms, compile_ms)`` of ``fn()``."""
        if key in self.seen:
            t0 = time.perf_counter()
            r = _block(fn())
            return r, _ms(t0), 0.0
        t0 = time.perf_counter()
        _block(fn())
        first = _ms(t0)
        t0 = time.perf_counter()
        r = _block(fn())
        dt = _ms(t0)
        comp = max(first - dt, 0.0)
        self.seen.add(key)
        self.total_ms += comp
        return r, dt, comp


#: Programs this process has compiled (JAX keeps them in memory across sweeps).
_WARM = _Warm()


class _Fields:
    """The fields of a chunk's frames: per frame (loop) or one batched field (from
    ``carve_batch``), handed to the fit without unstacking and restacking."""

    def __init__(self, n, batched=None):
        self.items = [None] * n
        self.batched = batched

    def ok(self, i) -> bool:
        return self.batched is not None or self.items[i] is not None

    def one(self, i):
        if self.batched is not None:
            import jax
            return jax.tree.map(lambda x: x[i], self.batched)
        return self.items[i]

    def stacked(self, idx):
        """The fields of frames ``idx`` with a leading batch axis."""
        if self.batched is not None:
            import jax
            import jax.numpy as jnp
            n = self.batched.sdf.shape[0]
            if list(idx) == list(range(n)):
                return self.batched
            ix = jnp.asarray(idx)
            return jax.tree.map(lambda x: x[ix], self.batched)
        return _stack([self.items[i] for i in idx])


@functools.lru_cache(maxsize=1)
def _centre_fn():
    import jax
    import jax.numpy as jnp
    from .hand import skin
    # The expression of jaxhand.fit.api's crop centre, so that the crop is the same.
    return jax.jit(lambda model, pose: jnp.mean(skin(model, pose), axis=0))


def hand_centres(model, poses) -> list:
    """The crop centres (3,) (mm) ``fit_frame`` uses for start poses: the mean vertex."""
    import jax.numpy as jnp
    f = _centre_fn()
    return [f(model, jnp.asarray(p, jnp.float32)) for p in poses]


@functools.lru_cache(maxsize=1)
def _field_batch_fn():
    import jax
    from .field import build_field
    return jax.jit(jax.vmap(lambda vm, c: build_field(vm, center=c)))


def _carve_frames(masks_list, cams, level, cfg, mode, warm: _Warm, vkey, batch: int = 1, centers=None):
    """Fields of the frames, ``(fields, n_voxels, t_carve, t_field, t_compile, errors)``
    (per-frame ms; a failed frame has no field and its error text). ``centers``: per frame
    the world point (mm) its field's crop is centred on (as ``fit_frame``: the start pose's
    hand, :func:`hand_centres`), or None for the voxel model's bounding-box centre."""
    from .carve import carve, carve_batch
    from .field import build_field
    n = len(masks_list)
    nvox, errs = [0] * n, [""] * n
    tc, tf, tk = [0.0] * n, [0.0] * n, [0.0] * n
    if mode == "batch" and n > 1:
        try:
            # Padded to the chunk size (copies of the last frame): one program per chunk size.
            B = max(batch, n)
            st = np.stack(list(masks_list) + [masks_list[-1]] * (B - n))
            vmb, dt, comp = warm.timed(("carve_batch", vkey, level, B), lambda: carve_batch(
                st, cams, level=level, center=cfg.center, size=cfg.size))
            if centers is None:
                fb, dtf, compf = warm.timed(("field_batch", level, B), lambda: build_field(vmb))
            else:
                import jax.numpy as jnp
                C = jnp.stack(list(centers) + [centers[-1]] * (B - n))
                fb, dtf, compf = warm.timed(("field_batch_c", level, B), lambda: _field_batch_fn()(vmb, C))
            fields = _Fields(n, fb)
            for i in range(n):
                tc[i], tf[i] = dt / n, dtf / n
                nvox[i] = int(vmb.frame(i).n_occupied)
            tk[0] += comp + compf
            return fields, nvox, tc, tf, tk, errs
        except JaxhandError:
            pass  # find the failing frame(s) one by one
    fields = _Fields(n)
    for i, m in enumerate(masks_list):
        try:
            vm, tc[i], comp = warm.timed(("carve", vkey, level), lambda: carve(
                m, cams, level=level, center=cfg.center, size=cfg.size))
            tk[i] += comp
        except JaxhandError as e:
            errs[i] = f"carve: {type(e).__name__}: {e}"
            continue
        try:
            c = None if centers is None else centers[i]
            fields.items[i], tf[i], comp = warm.timed(("field", level, c is None), lambda: build_field(vm, center=c))
            tk[i] += comp
            nvox[i] = int(vm.n_occupied)
        except JaxhandError as e:
            errs[i] = f"field: {type(e).__name__}: {e}"
    return fields, nvox, tc, tf, tk, errs


def _stack(trees):
    import jax
    import jax.numpy as jnp
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _fit_frames(ms: MethodSpec, model, fields: _Fields, idx, starts, covs, mode, batch, n_dev, warm: _Warm, key):
    """Fit frames ``idx`` of ``fields`` from ``starts`` by :func:`jaxhand.fit.fit_batch`;
    per frame ``(pose, trace_pose, trace_cost, trace_inside, iterations, ok, status,
    t_fit_ms, batch_size, n_devices, t_compile_ms)`` as NumPy. ``loop``: one call per frame
    (timed per frame); ``vmap``: one call for the chunk, padded to ``batch`` frames (one
    program per chunk size) and sharded over ``n_dev`` devices."""
    from .fit.batch import fit_batch
    n = len(idx)
    need_cov = ms.method == "lm" and ms.lm.objective == "full" and ms.lm.w_cover > 0
    if mode == "loop" or n == 0:
        calls = [([fields.one(i)], np.asarray(p0)[None], [cov] if need_cov else None, 1)
                 for i, p0, cov in zip(idx, starts, covs)]
        wkey = ("fit", key)
    else:
        calls = [(fields.stacked(idx), np.stack(starts), list(covs) if need_cov else None, n)]
        wkey = ("vfit", key, -(-max(batch, n) // n_dev) * n_dev, n_dev)
    out = []
    for F, P0, C, k in calls:
        res, dt, comp = warm.timed(wkey, lambda: fit_batch(model, F, P0, C, ms.settings, mode=mode,
                                                           devices=n_dev, pad_to=batch))
        pose, tp, tc, tr, it, ok = (np.asarray(x) for x in (res.pose, res.trace_pose, res.trace_cost,
                                                               res.trace_inside, res.iterations, res.ok))
        status = res.status
        for i in range(k):
            out.append((pose[i], tp[i], tc[i], tr[i], int(it[i]), bool(ok[i]), status[i], dt / k,
                        res.batch_size, res.n_devices, comp if i == 0 else 0.0))
    return out


def _degmm(pose) -> list[float]:
    p = np.asarray(pose, np.float64).copy()
    p[3:] = np.degrees(p[3:])
    return p.astype(np.float32).tolist()


@functools.lru_cache(maxsize=1)
def _tips_fn():
    import jax
    from .hand import fingertips
    return jax.jit(jax.vmap(fingertips, in_axes=(None, 0)))


def _errors(poses, truth, model) -> dict:
    """:func:`jaxhand.fit.pose_errors` of poses (T, 31) against one truth (31,), the
    fingertips of all T in one jitted call."""
    import jax.numpy as jnp
    from .fit.common import pose_errors
    P = np.asarray(poses, np.float64)
    e = pose_errors(P, np.asarray(truth, np.float64)[None])
    Q = np.concatenate([P, truth[None]])
    n = -(-len(Q) // 64) * 64  # padded: one compiled program for every trace length up to 63
    Q = np.concatenate([Q, np.repeat(Q[-1:], n - len(Q), 0)])
    tips = np.asarray(_tips_fn()(model, jnp.asarray(Q, jnp.float32)), np.float64)
    e["tip_mm"] = np.linalg.norm(tips[:len(P)] - tips[len(P)], axis=-1).mean(-1)
    return e


def _row(cfg, ctx, k: RowKey, start, fit, nvox, t_sim, t_carve, t_field, t_comp, err, backend, proc):
    from .fit.common import pose_errors
    ms = cfg.methods[k.method]
    dg = cfg.degradations[k.deg]
    st = cfg.starts[k.start]
    truth = ctx.truth[k.pose]
    e0 = pose_errors(start, truth)
    row = {
        "row_id": row_id(cfg, k, ctx.names), "row_index": _row_index(cfg, k),
        "pose": ctx.names[k.pose], "pose_index": k.pose, "views": cfg.views[k.view],
        "n_views": len(_rig(cfg.views[k.view])), "degradation": dg.name, "noise_px": dg.noise_px,
        "morph_px": dg.morph_px, "drop_blobs": dg.drop_blobs, "calib_deg": dg.calib_deg,
        "calib_mm": dg.calib_mm, "start": st.name, "start_perturb_deg": st.perturb_deg,
        "level": cfg.levels[k.level], "voxel_mm": cfg.size / 2 ** cfg.levels[k.level],
        "method": ms.name, "solver": ms.method, "objective": ms.objective,
        "truth_pose": _degmm(truth), "start_pose": _degmm(start),
        "start_err_mean_deg": float(e0["mean_deg"]), "n_voxels": int(nvox),
        "t_sim_ms": t_sim, "t_carve_ms": t_carve, "t_field_ms": t_field, "t_compile_ms": t_comp,
        "backend": backend, "process": proc,
    }
    if fit is None:
        nan = float("nan")
        row.update({"fit_pose": [nan] * len(truth), "err_dof_deg": [nan] * (len(truth) - 6),
                    "err_mean_deg": nan, "err_max_deg": nan, "tip_mm": nan, "inside_rate": nan,
                    "iterations": 0, "ok": False, "status": "error", "error": err,
                    "t_fit_ms": 0.0, "t_total_ms": t_sim + t_carve + t_field, "batch_size": 1, "n_devices": 1,
                    "trace_err_mean_deg": [], "trace_err_max_deg": [], "trace_tip_mm": [],
                    "trace_inside": [], "trace_cost": [], "trace_err_dof_deg": None})
        return row
    pose, tp, tc, tr, it, ok, status, t_fit, bsz, ndev, t_comp = fit
    row["t_compile_ms"] += t_comp
    et = _errors(np.concatenate([tp, pose[None]]), truth, ctx.model)
    e = {k: v[-1] for k, v in et.items()}
    et = {k: v[:-1] for k, v in et.items()}
    row.update({
        "fit_pose": _degmm(pose), "err_dof_deg": e["per_dof_deg"].astype(np.float32).tolist(),
        "err_mean_deg": float(e["mean_deg"]), "err_max_deg": float(e["max_deg"]), "tip_mm": float(e["tip_mm"]),
        "inside_rate": float(tr[-1]), "iterations": int(it), "ok": bool(ok), "status": status, "error": "",
        "t_fit_ms": float(t_fit), "t_total_ms": float(t_sim + t_carve + t_field + t_fit),
        "batch_size": int(bsz), "n_devices": int(ndev),
        "trace_err_mean_deg": et["mean_deg"].astype(np.float32).tolist(),
        "trace_err_max_deg": et["max_deg"].astype(np.float32).tolist(),
        "trace_tip_mm": np.asarray(et["tip_mm"], np.float32).tolist(),
        "trace_inside": np.asarray(tr, np.float32).tolist(), "trace_cost": np.asarray(tc, np.float32).tolist(),
        "trace_err_dof_deg": et["per_dof_deg"].astype(np.float32).tolist() if cfg.store_trace_dof else None,
    })
    return row


def run_sweep(cfg: SweepConfig, out, *, restart: bool = False, model=None, process_id: int | None = None,
              num_processes: int | None = None, on_rows: Callable[[int], None] | None = None,
              quiet: bool = False, merge: bool = True):
    """Run (or resume) the sweep ``cfg`` into the folder ``out``.

    Rows already logged there are skipped; a folder made by a different config raises
    :class:`SweepRefused` (``restart=True`` discards it instead). With several processes
    (``process_id``/``num_processes``, default ``jax.process_index()``/``process_count()``)
    each runs its round-robin share of the work units. ``on_rows(n)`` is called after each
    logged batch with the number of rows this call has logged (tests interrupt through it).

    Returns the merged ``pyarrow.Table`` when this call completed the grid (and ``merge``),
    else ``None``.
    """
    import jax
    out = Path(out)
    pid = jax.process_index() if process_id is None else process_id
    nproc = jax.process_count() if num_processes is None else num_processes
    if restart and nproc > 1:
        raise ConfigError("restart with several processes would let one delete another's fresh rows: "
                          "clear the folder once (a one-process --restart, or rm) and start the processes again")
    _prepare_out(cfg, out, restart)
    batch, carve_mode, fit_mode, n_dev = choose_execution(cfg.run)
    backend = jax.default_backend()
    ctx = _Ctx(cfg, model)
    warm = _WARM
    warm.total_ms = 0.0
    done = set(read_rows(out).column("row_id").to_pylist())
    units = [u for i, u in enumerate(_work_units(cfg, batch)) if i % nproc == pid]
    L, M, S = len(cfg.levels), len(cfg.methods), len(cfg.starts)
    my_total = sum(len(c) for _, _, c in units) * L * M * S
    keys_of = lambda v, d, p, s, l, m: RowKey(p, v, d, s, l, m)  # noqa: E731
    my_done = sum(1 for v, d, c in units for p in c for s in range(S) for l in range(L) for m in range(M)
                  if row_id(cfg, keys_of(v, d, p, s, l, m), ctx.names) in done)
    bar = None
    if cfg.run.progress and not quiet:
        from tqdm import tqdm
        bar = tqdm(total=my_total, initial=my_done, unit="fit", desc=f"sweep {cfg.name}"
                   + (f" [{pid}/{nproc}]" if nproc > 1 else ""), dynamic_ncols=True, smoothing=0.1,
                   file=sys.stderr)
    log = _RowLog(out / "rows" / f"p{pid:03d}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}.arrows")
    logged = 0
    t_start = time.perf_counter()
    try:
        for v, d, chunk in units:
            todo = {(l, m, s): [p for p in chunk if row_id(cfg, keys_of(v, d, p, s, l, m), ctx.names) not in done]
                    for l in range(L) for m in range(M) for s in range(S)}
            need = sorted({p for ps in todo.values() for p in ps})
            if not need:
                continue
            cams = ctx.cameras(v, d)
            masks, t_sim, sim_err, t_comp = {}, {}, {}, {p: 0.0 for p in need}
            for p in need:
                try:
                    masks[p], t_sim[p], t_comp[p] = warm.timed(("sim", cfg.views[v]), lambda: ctx.simulate(p, v, d))
                except JaxhandError as e:
                    sim_err[p] = f"simulate: {type(e).__name__}: {e}"
                    t_sim[p] = 0.0
            covs, cov_ms = {}, {}
            for l in range(L):
                for s in range(S):
                    ps_ls = sorted({p for m in range(M) for p in todo[(l, m, s)]})
                    if not ps_ls:
                        continue
                    ok_p = [p for p in ps_ls if p in masks]
                    starts = {p: ctx.start_pose(p, s) for p in ps_ls}
                    # As fit_frame: each field's crop is centred on its start pose's hand (so
                    # a frame is carved once per level and start).
                    fields, nvox, tcv, tfd, tk, errs = _carve_frames(
                        [masks[p] for p in ok_p], cams, cfg.levels[l], cfg, carve_mode, warm, cfg.views[v], batch,
                        centers=hand_centres(ctx.model, [starts[p] for p in ok_p]))
                    per = {p: (i if fields.ok(i) else None, nvox[i], tcv[i], tfd[i], errs[i])
                           for i, p in enumerate(ok_p)}
                    for i, p in enumerate(ok_p):
                        t_comp[p] += tk[i]
                    for p in ps_ls:
                        if p not in per:
                            per[p] = (None, 0, 0.0, 0.0, sim_err[p])
                    for m in range(M):
                        ms = cfg.methods[m]
                        ps = todo[(l, m, s)]
                        if not ps:
                            continue
                        good = [p for p in ps if per[p][0] is not None]
                        need_cov = ms.method == "lm" and ms.lm.objective == "full" and ms.lm.w_cover > 0
                        if need_cov:
                            from .fit.lm import make_coverage
                            for p in good:
                                if p not in covs:
                                    t0 = time.perf_counter()
                                    covs[p] = make_coverage(masks[p], cams, cfg.center)
                                    cov_ms[p] = _ms(t0)
                        fits = _fit_frames(ms, ctx.model, fields, [per[p][0] for p in good], [starts[p] for p in good],
                                           [covs.get(p) for p in good], fit_mode, batch, n_dev, warm,
                                           (ms.method, ms.settings, cfg.levels[l], len(cams)))
                        fit_of = dict(zip(good, fits))
                        if need_cov:  # the coverage data is part of the fit's cost (as in fit_frame)
                            fit_of = {p: f[:7] + (f[7] + cov_ms[p],) + f[8:] for p, f in fit_of.items()}
                        rows = []
                        for p in ps:
                            f, nv, tc_, tf_, err = per[p]
                            rows.append(_row(cfg, ctx, keys_of(v, d, p, s, l, m), starts[p], fit_of.get(p), nv,
                                             t_sim[p], tc_, tf_, t_comp[p], err, backend, pid))
                            t_comp[p] = 0.0  # compile time counts once, on the first row that paid it
                        log.append(rows)
                        logged += len(rows)
                        done.update(r["row_id"] for r in rows)
                        if bar is not None:
                            bar.update(len(rows))
                        if on_rows is not None:
                            on_rows(logged)
    except KeyboardInterrupt:
        if not quiet:
            print(f"\ninterrupted: {logged} rows of this run are saved in {log.path}; "
                  "rerun the same command to resume", file=sys.stderr)
        raise
    finally:
        log.close()
        if bar is not None:
            bar.close()
        if log.n == 0:
            log.path.unlink(missing_ok=True)
    if not quiet and logged:
        dt = time.perf_counter() - t_start
        print(f"process {pid}: {logged} rows in {dt:.1f} s ({logged / max(dt, 1e-9):.2f} fits/s, of which "
              f"{warm.total_ms / 1e3:.1f} s compiling; batch {batch}, carve {carve_mode}, fit {fit_mode}, "
              f"{n_dev} device(s), {backend})", file=sys.stderr)
    from .io import write_json_atomic
    write_json_atomic(out / f"done-p{pid:03d}-of-{nproc:03d}.json", {"process": pid, "rows": logged})
    if not merge:
        return None
    if nproc > 1 and not all((out / f"done-p{i:03d}-of-{nproc:03d}.json").exists() for i in range(nproc)):
        return None  # another process will merge when it finishes last
    try:
        return merge_results(out, cfg=cfg, quiet=quiet)
    except ConfigError as e:
        if not quiet:
            print(f"not merged yet: {e}", file=sys.stderr)
        return None


def merge_results(out, *, cfg: SweepConfig | None = None, quiet: bool = False, allow_missing: bool = False):
    """Merge the row logs of every process under ``out`` into ``out/results.parquet``
    (grid order, no duplicates; written atomically) and write ``summary.md``/``.csv``.
    Raises :class:`ConfigError` if rows are missing (unless ``allow_missing``)."""
    import pyarrow as pa
    out = Path(out)
    cfg = cfg or _load_out_config(out)
    tab = read_rows(out)
    expected = {row_id(cfg, k) for k in enumerate_rows(cfg)}
    have = set(tab.column("row_id").to_pylist())
    extra = have - expected
    if extra:
        raise ConfigError(f"{out}: {len(extra)} logged rows are not in the sweep's grid (e.g. {sorted(extra)[0]})")
    missing = expected - have
    if missing and not allow_missing:
        raise ConfigError(f"{out}: {len(missing)} of {len(expected)} rows are missing (e.g. {sorted(missing)[0]}); "
                          "run the sweep again to finish it, or merge with allow_missing")
    order = np.argsort(np.asarray(tab.column("row_index").to_pylist(), np.int64), kind="stable")
    tab = tab.take(pa.array(order))
    meta = dict(tab.schema.metadata or {})
    meta[b"jaxhand.sweep_config"] = (out / "sweep.json").read_bytes()
    tab = tab.replace_schema_metadata(meta)
    _write_parquet_atomic(out / "results.parquet", tab)
    rows = summary_table(tab)
    from .io import write_bytes_atomic
    write_bytes_atomic(out / "summary.md", (format_summary(rows) + "\n").encode())
    hdr = list(rows[0]) if rows else []
    csv = ",".join(hdr) + "\n" + "".join(",".join(str(r[h]) for h in hdr) + "\n" for r in rows)
    write_bytes_atomic(out / "summary.csv", csv.encode())
    if not quiet:
        print(f"wrote {out / 'results.parquet'} ({tab.num_rows} rows)")
        print(format_summary(rows))
    return tab


# --------------------------------------------------------------------------- summary


def summary_table(table) -> list[dict]:
    """Per (level, method): rows, ok %, mean / 95th percentile / max of the mean joint
    error (deg), worst joint (deg), fingertip mm, inside rate, ms per fitted frame (total
    and fit)."""
    cols = {c: table.column(c).to_pylist() for c in
            ("level", "method", "err_mean_deg", "err_max_deg", "tip_mm", "inside_rate", "t_total_ms",
             "t_fit_ms", "ok")}
    groups: dict = {}
    for i in range(table.num_rows):
        groups.setdefault((cols["level"][i], cols["method"][i]), []).append(i)
    method_order = list(dict.fromkeys(cols["method"]))
    out = []
    for (lv, m) in sorted(groups, key=lambda k: (k[0], method_order.index(k[1]))):
        ix = groups[(lv, m)]
        g = lambda c: np.asarray([cols[c][i] for i in ix], np.float64)  # noqa: E731
        e = g("err_mean_deg")
        fin = e[np.isfinite(e)]
        q = lambda f, x: float(f(x)) if x.size else float("nan")  # noqa: E731
        out.append({
            "level": lv, "method": m, "rows": len(ix), "ok_pct": round(100.0 * float(np.mean(g("ok"))), 1),
            "err_mean_deg": round(q(np.mean, fin), 3), "err_p95_deg": round(q(lambda x: np.percentile(x, 95), fin), 3),
            "err_max_deg": round(q(np.max, fin), 3),
            "worst_joint_deg": round(q(np.max, g("err_max_deg")[np.isfinite(g("err_max_deg"))]), 2),
            "tip_mm": round(q(np.mean, g("tip_mm")[np.isfinite(g("tip_mm"))]), 2),
            "inside": round(q(np.mean, g("inside_rate")[np.isfinite(g("inside_rate"))]), 4),
            "ms_per_frame": round(q(np.mean, g("t_total_ms")), 1), "fit_ms": round(q(np.mean, g("t_fit_ms")), 1),
        })
    return out


def format_summary(rows: list[dict]) -> str:
    """The summary rows as a Markdown table."""
    if not rows:
        return "(no rows)"
    hdr = list(rows[0])
    cells = [[str(r[h]) for h in hdr] for r in rows]
    w = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(hdr)]
    line = lambda xs: "| " + " | ".join(x.rjust(w[i]) for i, x in enumerate(xs)) + " |"  # noqa: E731
    return "\n".join([line(hdr), "|" + "|".join("-" * (x + 2) for x in w) + "|"] + [line(c) for c in cells])


# --------------------------------------------------------------------------- CLI


def _parse(argv):
    ap = argparse.ArgumentParser(prog="python -m jaxhand.sweep", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="See docs/sweeps.md for the config format and the result columns.")
    ap.add_argument("--config", help="sweep TOML (configs/sweep_*.toml); omitted: the defaults")
    ap.add_argument("--out", help="sweep folder (with --plot: the figure folder)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key with a TOML value, e.g. --set levels=[5,6] --set poses.random=8")
    ap.add_argument("--levels", help="comma-separated octree levels, e.g. 5,6,7,8")
    ap.add_argument("--views", help="comma-separated view sets, e.g. 3view,4view,ring6")
    ap.add_argument("--methods", help="comma-separated methods: paper, lm, lm-paper, lm-full")
    ap.add_argument("--poses", help="comma-separated named poses")
    ap.add_argument("--random", type=int, help="number of random poses")
    ap.add_argument("--seed", type=int, help="seed of the random poses")
    ap.add_argument("--batch", type=int, help="frames per chunk (0 = auto)")
    ap.add_argument("--carve-mode", choices=("auto", "loop", "batch"))
    ap.add_argument("--fit-mode", choices=("auto", "loop", "vmap"))
    ap.add_argument("--devices", type=int, help="local devices to shard the vmapped fit over (0 = all)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--compile-cache", metavar="DIR",
                    help="JAX persistent compilation cache folder (reruns skip most compile time)")
    ap.add_argument("--restart", action="store_true", help="discard results of another config in --out")
    ap.add_argument("--coordinator", help="host:port of process 0 (multi-process run, jax.distributed)")
    ap.add_argument("--num-processes", type=int)
    ap.add_argument("--process-id", type=int)
    ap.add_argument("--distributed", action="store_true",
                    help="call jax.distributed.initialize() with auto-detected cluster settings (SLURM, ...)")
    ap.add_argument("--merge", metavar="DIR", help="merge the row logs of a sweep folder into results.parquet")
    ap.add_argument("--allow-missing", action="store_true", help="with --merge: merge an unfinished sweep")
    ap.add_argument("--plot", metavar="RESULTS", help="draw the standard figures of a results.parquet into --out")
    return ap.parse_args(argv)


def _flag_sets(a) -> list[str]:
    s = list(a.set)
    csv = lambda x: "[" + ",".join(json.dumps(t.strip()) for t in x.split(",") if t.strip()) + "]"  # noqa: E731
    if a.levels:
        s.append(f"levels=[{a.levels}]")
    if a.views:
        s.append(f"views={csv(a.views)}")
    if a.methods:
        s.append(f"methods={csv(a.methods)}")
    if a.poses is not None:
        s.append(f"poses.named={csv(a.poses)}")
    for key, val in (("poses.random", a.random), ("poses.seed", a.seed), ("run.batch", a.batch),
                     ("run.devices", a.devices)):
        if val is not None:
            s.append(f"{key}={val}")
    if a.carve_mode:
        s.append(f'run.carve="{a.carve_mode}"')
    if a.fit_mode:
        s.append(f'run.fit="{a.fit_mode}"')
    if a.no_progress:
        s.append("run.progress=false")
    return s


def main(argv=None) -> int:
    a = _parse(argv)
    try:
        if a.plot:
            from .viz import plot_results
            out = Path(a.out or Path(a.plot).parent / "figures")
            paths = plot_results(a.plot, out)
            for p in paths:
                print(p)
            return 0
        if a.merge:
            merge_results(a.merge, allow_missing=a.allow_missing)
            return 0
        if not a.out:
            raise ConfigError("--out is required (the sweep folder)")
        if a.compile_cache:
            import jax
            jax.config.update("jax_compilation_cache_dir", str(a.compile_cache))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        if a.coordinator or a.distributed:
            # Before anything touches a JAX backend (the config's validation does).
            import jax
            if a.distributed:
                jax.distributed.initialize()
            else:
                if a.num_processes is None or a.process_id is None:
                    raise ConfigError("--coordinator needs --num-processes and --process-id")
                jax.distributed.initialize(coordinator_address=a.coordinator, num_processes=a.num_processes,
                                           process_id=a.process_id)
        cfg = load_sweep_config(a.config, _flag_sets(a))
        run_sweep(cfg, a.out, restart=a.restart)
        return 0
    except JaxhandError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
