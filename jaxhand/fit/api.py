"""One frame end to end: masks -> carve -> field -> fit, with per-stage timings.

This is what the CLI, the sweeps and the notebooks call. Compiled functions are cached
by shape and settings, so fitting many frames of one rig compiles once.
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
from ..errors import FitError
from ..field import build_field
from ..hand import HandModel, default_hand
from .common import METHODS, FitResult, LMSettings, PaperSettings, check_pose, needs_coverage
from .lm import fit_lm, make_coverage
from .paper import fit_paper

__all__ = ["FitSettings", "fit_frame", "carve_and_field", "hand_centre", "METHODS"]

@dataclasses.dataclass(frozen=True)
class FitSettings:
    """Everything a frame's fit needs besides the data. ``method``: ``paper`` or ``lm``;
    ``level``: the octree's finest level; ``center``/``size``: the workspace cube (mm);
    ``field_level``: the distance field's level (``None``: :func:`jaxhand.field.build_field`'s
    default, the octree's level up to 8, i.e. 2 mm cells for the 512 mm cube; a coarser
    field is faster to build, see docs/fitting.md); ``paper``/``lm``: the methods' own settings."""

    method: str = "lm"
    level: int = 7
    center: tuple = (0.0, 0.0, 0.0)
    size: float = 512.0
    field_level: int | None = None
    paper: PaperSettings = PaperSettings()
    lm: LMSettings = LMSettings()

    def __post_init__(self):
        if self.method not in METHODS:
            raise FitError(f"unknown method {self.method!r}; expected one of {METHODS}")
        if not (1 <= int(self.level) <= 9):
            raise FitError(f"level must be in 1..9, got {self.level}")
        if self.field_level is not None and not (1 <= int(self.field_level) <= int(self.level)):
            raise FitError(f"field_level must be in 1..level ({self.level}), got {self.field_level}")


@jax.jit
def hand_centre(model, pose):
    """Mean of the posed hand's vertices (3,) (mm): where the field's crop is centred."""
    from ..hand import skin
    return jnp.mean(skin(model, pose), axis=0)


def carve_and_field(masks, cameras: Sequence[Camera], settings: FitSettings, *, center=None):
    """Carve ``masks`` and build the field, timed: ``(voxel_model, field, {"carve": ms,
    "field": ms})``. ``center``: where to centre the field's crop (the expected hand
    centre, :func:`hand_centre` of the start pose), so that a forearm in the silhouettes
    runs off the crop's border instead of pulling the crop off the fingers; ``None``: the
    voxel model's bounding box."""
    t0 = time.perf_counter()
    vm = carve(np.asarray(masks), cameras, level=settings.level, center=settings.center, size=settings.size)
    jax.block_until_ready(vm)
    t_carve = _ms(t0)
    t0 = time.perf_counter()
    field = build_field(vm, level=settings.field_level, center=center)
    jax.block_until_ready(field)
    return vm, field, {"carve": t_carve, "field": _ms(t0)}


def _ms(t0):
    return (time.perf_counter() - t0) * 1000.0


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
    t_carve, t_field = t["carve"], t["field"]
    t0 = time.perf_counter()
    if settings.method == "paper":
        res = fit_paper(model, field, p0, settings.paper)
    else:
        cov = make_coverage(masks, cameras, settings.center) if needs_coverage("lm", settings.lm) else None
        res = fit_lm(model, field, p0, settings.lm, coverage=cov)
    jax.block_until_ready(res.pose)
    t_fit = _ms(t0)
    times = {"silhouettes": float(time_silhouettes_ms), "carve": t_carve, "field": t_field, "fit": t_fit}
    times["total"] = sum(times.values())
    return dataclasses.replace(res, time_ms=times), vm
