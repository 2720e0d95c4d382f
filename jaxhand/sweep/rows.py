"""What one results row holds: the columns (:data:`COLUMNS`, with units), their Arrow
schema (:data:`SCHEMA`, the DOF names and units in its metadata), and :func:`make_row`,
which turns a (case, method)'s stage outputs into a row (errors against the truth per
iteration included).

Rows are written and read by :mod:`jaxhand.sweep.store`; the stages that produce their
inputs are :mod:`jaxhand.sweep.stages`.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pyarrow as pa

from ..fit import FINGER_DOFS, pose_errors
from ..fit.result import batch_fingertips
from ..hand import DOF_NAMES, N_DOF
from ..hand.skeleton import LENGTH_DOFS
from .config import SweepConfig, view_cameras
from .grid import RowKey, row_id, row_index
from .stages import FrameFit, SweepContext

__all__ = ["COLUMNS", "SCHEMA", "make_row", "pose_degrees_mm"]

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


def _schema() -> pa.Schema:
    lst = pa.list_(pa.float32())
    types = {"str": pa.string(), "i32": pa.int32(), "i64": pa.int64(), "f32": pa.float32(),
             "bool": pa.bool_(), "list": lst, "list2": pa.list_(lst)}
    meta = {"jaxhand.dof_names": json.dumps(list(DOF_NAMES)),
            "jaxhand.pose_units": "wrist_tx/ty/tz mm, every other DOF deg",
            "jaxhand.columns": json.dumps(COLUMNS)}
    return pa.schema([pa.field(n, types[t]) for n, t, _ in _COLS], metadata=meta)


#: The Arrow schema of the row logs and ``results.parquet``.
SCHEMA = _schema()

_ANGLES = np.asarray([i not in LENGTH_DOFS for i in range(N_DOF)])


def pose_degrees_mm(pose) -> list[float]:
    """A pose (31,) (mm / rad) as stored in a row: lengths mm, angles degrees (float32)."""
    p = np.asarray(pose, np.float64).copy()
    p[_ANGLES] = np.degrees(p[_ANGLES])
    return p.astype(np.float32).tolist()


def _errors(poses, truth, model) -> dict:
    """:func:`jaxhand.fit.pose_errors` of poses (T, 31) against one truth (31,), the
    fingertips of all T in one jitted call."""
    P = np.asarray(poses, np.float64)
    e = pose_errors(P, np.asarray(truth, np.float64)[None])
    Q = np.concatenate([P, truth[None]])
    n = -(-len(Q) // 64) * 64  # padded: one compiled program for every trace length up to 63
    Q = np.concatenate([Q, np.repeat(Q[-1:], n - len(Q), 0)])
    tips = np.asarray(batch_fingertips(model, jnp.asarray(Q, jnp.float32)), np.float64)
    e["tip_mm"] = np.linalg.norm(tips[:len(P)] - tips[len(P)], axis=-1).mean(-1)
    return e


def _case_columns(cfg: SweepConfig, ctx: SweepContext, k: RowKey, start) -> dict:
    """The columns that the grid coordinates and the start pose fix."""
    ms, dg, st = cfg.methods[k.method], cfg.degradations[k.deg], cfg.starts[k.start]
    truth = ctx.truth[k.pose]
    return {
        "row_id": row_id(cfg, k, ctx.names), "row_index": row_index(cfg, k),
        "pose": ctx.names[k.pose], "pose_index": k.pose, "views": cfg.views[k.view],
        "n_views": len(view_cameras(cfg.views[k.view])), "degradation": dg.name, "noise_px": dg.noise_px,
        "morph_px": dg.morph_px, "drop_blobs": dg.drop_blobs, "calib_deg": dg.calib_deg,
        "calib_mm": dg.calib_mm, "start": st.name, "start_perturb_deg": st.perturb_deg,
        "level": cfg.levels[k.level], "voxel_mm": cfg.size / 2 ** cfg.levels[k.level],
        "method": ms.name, "solver": ms.method, "objective": ms.objective,
        "truth_pose": pose_degrees_mm(truth), "start_pose": pose_degrees_mm(start),
        "start_err_mean_deg": float(pose_errors(start, truth)["mean_deg"]),
    }


def _failed_columns(error: str, t_stages: float) -> dict:
    nan = float("nan")
    return {"fit_pose": [nan] * N_DOF, "err_dof_deg": [nan] * len(FINGER_DOFS),
            "err_mean_deg": nan, "err_max_deg": nan, "tip_mm": nan, "inside_rate": nan,
            "iterations": 0, "ok": False, "status": "error", "error": error,
            "t_fit_ms": 0.0, "t_total_ms": t_stages, "batch_size": 1, "n_devices": 1,
            "trace_err_mean_deg": [], "trace_err_max_deg": [], "trace_tip_mm": [],
            "trace_inside": [], "trace_cost": [], "trace_err_dof_deg": None}


def _fit_columns(fit: FrameFit, truth, model, t_stages: float, store_trace_dof: bool) -> dict:
    et = _errors(np.concatenate([fit.trace_pose, fit.pose[None]]), truth, model)
    e = {k: v[-1] for k, v in et.items()}
    et = {k: v[:-1] for k, v in et.items()}
    f32 = lambda x: np.asarray(x, np.float32).tolist()  # noqa: E731
    return {
        "fit_pose": pose_degrees_mm(fit.pose), "err_dof_deg": f32(e["per_dof_deg"]),
        "err_mean_deg": float(e["mean_deg"]), "err_max_deg": float(e["max_deg"]), "tip_mm": float(e["tip_mm"]),
        "inside_rate": float(fit.trace_inside[-1]), "iterations": int(fit.iterations), "ok": bool(fit.ok),
        "status": fit.status, "error": "",
        "t_fit_ms": float(fit.t_fit_ms), "t_total_ms": float(t_stages + fit.t_fit_ms),
        "batch_size": int(fit.batch_size), "n_devices": int(fit.n_devices),
        "trace_err_mean_deg": f32(et["mean_deg"]), "trace_err_max_deg": f32(et["max_deg"]),
        "trace_tip_mm": f32(et["tip_mm"]), "trace_inside": f32(fit.trace_inside), "trace_cost": f32(fit.trace_cost),
        "trace_err_dof_deg": f32(et["per_dof_deg"]) if store_trace_dof else None,
    }


def make_row(cfg: SweepConfig, ctx: SweepContext, k: RowKey, start, fit: FrameFit | None, *, n_voxels: int,
             t_sim_ms: float, t_carve_ms: float, t_field_ms: float, t_compile_ms: float, error: str, backend: str,
             process: int) -> dict:
    """The results row of ``k`` (a dict over :data:`COLUMNS`): the grid coordinates, the
    ``start`` pose (31,), the ``fit`` (None where a stage failed with ``error``: NaN
    errors, status ``"error"``), the stage times (ms; the fit's compile time is added to
    ``t_compile_ms``)."""
    row = _case_columns(cfg, ctx, k, start)
    t_stages = t_sim_ms + t_carve_ms + t_field_ms
    row.update({"n_voxels": int(n_voxels), "t_sim_ms": t_sim_ms, "t_carve_ms": t_carve_ms, "t_field_ms": t_field_ms,
                "t_compile_ms": t_compile_ms + (fit.t_compile_ms if fit is not None else 0.0),
                "backend": backend, "process": process})
    if fit is None:
        row.update(_failed_columns(error, t_stages))
    else:
        row.update(_fit_columns(fit, ctx.truth[k.pose], ctx.model, t_stages, cfg.store_trace_dof))
    return row
