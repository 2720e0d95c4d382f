"""One frame end to end: masks -> carve -> field -> fit, with per-stage timings.

What it holds: :func:`fit_frame` (what the CLI and the shape calibration's pose refits
call for one frame), :func:`carve_and_field` (the carve and field stages, timed; the
tracker calls it per frame) and :func:`hand_centre` (where a field's crop is centred).
Compiled functions are cached by shape and settings, so fitting many frames of one rig
compiles once. The settings (:class:`FitSettings`, ``METHODS``) are in
:mod:`jaxhand.fit.settings` and re-exported here; batches of frames are in
:mod:`jaxhand.fit.batch`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..camera import Camera
from ..carve import carve
from ..field import build_field
from ..hand import HandModel, default_hand, skin
from .coverage import make_coverage
from .lm import fit_lm
from .paper import fit_paper
from .pose import check_pose
from .result import FitResult
from .settings import METHODS, FitSettings, needs_coverage

__all__ = ["FitSettings", "fit_frame", "carve_and_field", "hand_centre", "METHODS", "elapsed_ms"]


@jax.jit
def hand_centre(model, pose):
    """Mean of the posed hand's vertices (3,) (mm): where the field's crop is centred."""
    return jnp.mean(skin(model, pose), axis=0)


def elapsed_ms(t0: float) -> float:
    """Milliseconds since ``t0`` (a ``time.perf_counter()`` reading)."""
    return (time.perf_counter() - t0) * 1000.0


def carve_and_field(masks, cameras: Sequence[Camera], settings: FitSettings, *, center=None):
    """Carve ``masks`` and build the field, timed: ``(voxel_model, field, {"carve": ms,
    "field": ms})``. ``center``: where to centre the field's crop (the expected hand
    centre, :func:`hand_centre` of the start pose), so that a forearm in the silhouettes
    runs off the crop's border instead of pulling the crop off the fingers; ``None``: the
    voxel model's bounding box."""
    t0 = time.perf_counter()
    vm = carve(np.asarray(masks), cameras, level=settings.level, center=settings.center, size=settings.size)
    jax.block_until_ready(vm)
    t_carve = elapsed_ms(t0)
    t0 = time.perf_counter()
    field = build_field(vm, level=settings.field_level, center=center)
    jax.block_until_ready(field)
    return vm, field, {"carve": t_carve, "field": elapsed_ms(t0)}


def fit_frame(masks, cameras: Sequence[Camera], init_pose, settings: FitSettings = FitSettings(), *,
              model: HandModel | None = None, time_silhouettes_ms: float = 0.0) -> tuple[FitResult, object]:
    """Fit one frame: carve ``masks`` (N, H, W), build the field, run the method from
    ``init_pose`` (31,). Returns ``(result, voxel_model)``; ``result.time_ms`` holds
    ``silhouettes``, ``carve``, ``field``, ``fit`` and ``total`` in ms.

    A fit that ends with NaN is returned flagged (``ok`` false, status ``nan``), never
    silently; an unusable frame (empty masks, hand outside the workspace) raises a
    :class:`jaxhand.JaxhandError`.
    """
    model = model or default_hand()
    p0 = check_pose(init_pose, "init_pose")
    masks = np.asarray(masks)
    vm, field, t = carve_and_field(masks, cameras, settings, center=hand_centre(model, p0))
    t0 = time.perf_counter()
    if settings.method == "paper":
        res = fit_paper(model, field, p0, settings.paper)
    else:
        cov = make_coverage(masks, cameras, settings.center) if needs_coverage("lm", settings.lm) else None
        res = fit_lm(model, field, p0, settings.lm, coverage=cov)
    jax.block_until_ready(res.pose)
    times = {"silhouettes": float(time_silhouettes_ms), **t, "fit": elapsed_ms(t0)}
    times["total"] = sum(times.values())
    return dataclasses.replace(res, time_ms=times), vm
