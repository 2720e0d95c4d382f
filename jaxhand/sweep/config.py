"""A sweep's config: the specs of its grid (poses, view sets, degradations, start poses,
octree levels, methods) and its run options, read from TOML (``configs/sweep_*.toml``)
with ``--set`` overrides; and a config's identity and hash (what a sweep folder's results
depend on, and how a changed config is told apart).

TOML tables become settings through :func:`jaxhand.config.build_settings`, the one
builder of jaxhand's configs. This module holds no rows and runs nothing: the rows of a
grid are :mod:`jaxhand.sweep.grid`, running them :mod:`jaxhand.sweep.run`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import tomllib
from typing import Any, Sequence

from ..camera import WORKSPACE_CENTER, WORKSPACE_SIZE_MM, rig
from ..config import build_settings
from ..errors import ConfigError, JaxhandError
from ..files import check_keys, read_toml
from ..fit import METHODS, LMSettings, PaperSettings
from ..sim import POSE_NAMES, Degradation

__all__ = [
    "SweepRefused", "PoseSpec", "DegradationSpec", "StartSpec", "MethodSpec", "RunOptions", "SweepConfig",
    "view_cameras", "sweep_config_from_dict", "apply_overrides", "load_sweep_config", "config_identity",
    "config_hash", "config_from_identity", "identity_changes", "START_KINDS",
]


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
class DegradationSpec(Degradation):
    """One named silhouette degradation of the grid: a :class:`jaxhand.sim.Degradation`
    (its fields: ``noise_px`` outline noise, ``morph_px`` dilation (> 0) / erosion (< 0),
    ``drop_blobs`` discs of ``blob_px`` removed, ``calib_deg``/``calib_mm`` camera error,
    ``seed``) with the ``name`` its rows carry. The mask noise is drawn per pose (seed
    ``[seed, pose_index]``); the camera error once per degradation (one miscalibrated rig
    for every frame)."""

    name: str = "clean"

    @property
    def is_clean(self) -> bool:
        return (self.noise_px == 0 and self.morph_px == 0 and self.drop_blobs == 0
                and self.calib_deg == 0 and self.calib_mm == 0)


#: What a start pose's finger DOFs come from (see :class:`StartSpec`).
START_KINDS = ("flat", "truth", "named")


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
        if self.kind not in START_KINDS:
            raise ConfigError(f"[[starts]] {self.name!r}: kind must be one of {START_KINDS}, got {self.kind!r}")
        if self.kind == "named" and self.pose not in POSE_NAMES:
            raise ConfigError(f"[[starts]] {self.name!r}: pose {self.pose!r} is not one of {list(POSE_NAMES)}")
        if self.perturb_deg < 0:
            raise ConfigError(f"[[starts]] {self.name!r}: perturb_deg must be >= 0")


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """A fitting method of the grid: ``method`` (one of ``jaxhand.fit.METHODS``) with its
    settings (``PaperSettings`` / ``LMSettings``; the lm ``objective`` is one of them)."""

    name: str
    method: str
    paper: Any = None
    lm: Any = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"[[methods]] {self.name!r}: method must be one of {METHODS}, got {self.method!r}")

    @property
    def objective(self) -> str:
        return self.lm.objective if self.method == "lm" else ""

    @property
    def settings(self):
        return self.paper if self.method == "paper" else self.lm


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How a sweep runs (not part of its identity: a sweep may resume with other options).

    ``batch``: frames per chunk (``0`` = auto: on a CPU four per thread of
    :mod:`jaxhand.parallel`, fitted side by side, 8 on 2 cores; 64 on an accelerator);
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


def _default_methods(paper=None, lm=None) -> tuple:
    paper = paper or PaperSettings()
    lm = lm or LMSettings()
    return tuple(MethodSpec(m, m, paper, lm) for m in METHODS)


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
    center: tuple = WORKSPACE_CENTER
    size: float = WORKSPACE_SIZE_MM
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
            view_cameras(v)  # raises for an unknown rig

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
def view_cameras(name: str) -> tuple:
    """The cameras of the view set ``name`` (:func:`jaxhand.camera.rig`), cached; an
    unknown name is a :class:`ConfigError`."""
    try:
        return tuple(rig(name))
    except JaxhandError as e:
        raise ConfigError(f"sweep config: views: {e}") from None


# --------------------------------------------------------------------------- TOML


def _method_from(item, i, paper_base, lm_base, where):
    if isinstance(item, str):
        # "paper", "lm", "lm-paper" / "lm-full" (lm with that objective).
        if item in METHODS:
            return MethodSpec(item, item, paper_base, lm_base)
        if item.startswith("lm-"):
            lm = build_settings(LMSettings, {**dataclasses.asdict(lm_base), "objective": item[3:]},
                                f"{where} {item!r}")
            return MethodSpec(item, "lm", paper_base, lm)
        raise ConfigError(f"{where}: unknown method {item!r}; expected 'paper', 'lm', 'lm-paper', 'lm-full' "
                          "or a table {name, method, paper = {...}, lm = {...}}")
    if not isinstance(item, dict):
        raise ConfigError(f"{where}[{i}]: expected a method name or a table")
    check_keys(item, ("name", "method", "paper", "lm"), f"{where}[{i}]", required=("method",), error=ConfigError)
    name = item.get("name", item["method"])
    paper = build_settings(PaperSettings, {**dataclasses.asdict(paper_base), **item.get("paper", {})},
                           f"{where} {name!r} paper")
    lm = build_settings(LMSettings, {**dataclasses.asdict(lm_base), **item.get("lm", {})}, f"{where} {name!r} lm")
    return MethodSpec(str(name), item["method"], paper, lm)


_TOP = ("name", "poses", "views", "degradations", "starts", "levels", "methods", "center", "size",
        "store_trace_dof", "run", "paper", "lm")
_PLAIN = ("name", "views", "levels", "center", "size", "store_trace_dof")


def sweep_config_from_dict(doc: dict, where: str = "sweep config") -> SweepConfig:
    """Build a :class:`SweepConfig` from a parsed TOML document (see configs/sweep_*.toml).

    ``[paper]``/``[lm]`` give every method's base settings; ``methods`` is a list of names
    (``"paper"``, ``"lm"``, ``"lm-paper"``, ``"lm-full"``) or of tables
    ``{name, method, paper = {...}, lm = {...}}`` that override the base."""
    check_keys(doc, _TOP, where, error=ConfigError)
    paper = build_settings(PaperSettings, doc.get("paper", {}), f"{where} [paper]")
    lm = build_settings(LMSettings, doc.get("lm", {}), f"{where} [lm]")
    methods = tuple(_method_from(m, i, paper, lm, f"{where} methods")
                    for i, m in enumerate(doc.get("methods", list(METHODS))))
    poses = build_settings(PoseSpec, doc.get("poses", {}), f"{where} [poses]")
    degs = tuple(build_settings(DegradationSpec, d, f"{where} [[degradations]][{i}]")
                 for i, d in enumerate(doc.get("degradations", [{}])))
    starts = tuple(build_settings(StartSpec, s, f"{where} [[starts]][{i}]")
                   for i, s in enumerate(doc.get("starts", [{}])))
    run = build_settings(RunOptions, doc.get("run", {}), f"{where} [run]")
    top = {k: v for k, v in doc.items() if k in _PLAIN}
    if isinstance(top.get("views"), str):
        top["views"] = [top["views"]]
    if isinstance(top.get("levels"), int):
        top["levels"] = [top["levels"]]
    return build_settings(SweepConfig, top, where, poses=poses, degradations=degs, starts=starts, methods=methods,
                          run=run)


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
    doc = read_toml(path, what="sweep config") if path is not None else {}
    return sweep_config_from_dict(apply_overrides(doc, sets), f"sweep config {path or '(defaults)'}")


# --------------------------------------------------------------------------- identity


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_plain(x) for x in obj]
    return obj


def config_identity(cfg: SweepConfig) -> dict:
    """What a sweep's results depend on, as plain JSON types: the config without its name
    and :class:`RunOptions`."""
    d = _plain(cfg)
    d.pop("run")
    d.pop("name")
    for m in d["methods"]:  # a method depends on its own settings only
        m.pop("lm" if m["method"] == "paper" else "paper")
    return d


def config_hash(cfg: SweepConfig) -> str:
    """16 hex digits of the SHA-256 of :func:`config_identity` (keys sorted)."""
    return hashlib.sha256(json.dumps(config_identity(cfg), sort_keys=True).encode()).hexdigest()[:16]


def config_from_identity(d: dict, name: str = "sweep") -> SweepConfig:
    """The :class:`SweepConfig` (default run options) that :func:`config_identity` of
    ``d`` came from (a method keeps the default settings of the solver it does not use)."""
    where = "sweep.json config"
    mk = lambda cls, table, what: build_settings(cls, table, f"{where} {what}")  # noqa: E731
    methods = tuple(MethodSpec(m["name"], m["method"], mk(PaperSettings, m.get("paper", {}), m["name"]),
                               mk(LMSettings, m.get("lm", {}), m["name"])) for m in d["methods"])
    return build_settings(
        SweepConfig, {k: d[k] for k in ("views", "levels", "center", "size", "store_trace_dof")}, where, name=name,
        poses=mk(PoseSpec, d["poses"], "poses"), methods=methods,
        degradations=tuple(mk(DegradationSpec, x, "degradations") for x in d["degradations"]),
        starts=tuple(mk(StartSpec, x, "starts") for x in d["starts"]))


def identity_changes(old, new, path: str = "") -> list[str]:
    """Human-readable differences between two identity dicts (``key: old -> new``)."""
    out = []
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            if k not in old:
                out.append(f"{path}{k}: (absent) -> {json.dumps(new[k])}")
            elif k not in new:
                out.append(f"{path}{k}: {json.dumps(old[k])} -> (absent)")
            else:
                out += identity_changes(old[k], new[k], f"{path}{k}.")
    elif isinstance(old, list) and isinstance(new, list) and len(old) == len(new) and old != new:
        for i, (x, y) in enumerate(zip(old, new)):
            out += identity_changes(x, y, f"{path.rstrip('.')}[{i}].")
    elif old != new:
        out.append(f"{path.rstrip('.')}: {json.dumps(old)} -> {json.dumps(new)}")
    return out
