"""Start poses for a frame whose hand base (and side) is unknown.

The voxel model's principal axes give the hand's long axis up to sign; the palm normal is
not reliable (a fist or a hand seen edge-on has no flat side), so the starts are flat hands
along both directions of the long axis, each turned about it in ``turns`` steps, open and
half-closed (:func:`start_hypotheses`: 16 starts by default, both palm normals and both
edge-on orientations among them). Every start is refined by a short LM solve with the wrist free,
all in one batch (:func:`refine_starts`), and scored by how well the model's silhouettes
then agree with the masks in every view (the mean IoU of :func:`jaxhand.fit.quality.assess`),
not by the voxel cost: a hand turned end for end or mirrored can lie inside the hull as well
as the right one, but it does not draw the right silhouettes. :func:`locate` does this for
each candidate side.

What it holds: :func:`pca_hypotheses` (the older four PCA starts), :func:`start_hypotheses`,
:func:`refine_starts`, :func:`locate`, the restarts of a located fit that is not good
(:func:`restart_starts`, :func:`straightened_starts`, :func:`curled_starts`), and :func:`init_from_voxels` (the
best PCA start by voxel cost, kept for callers without masks). It does not fit the fingers (that is
:func:`jaxhand.fit.api.fit_frame`'s full solve from the start it returns).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..camera import Camera
from ..carve import carve_with_room
from ..cpu_options import top_level_jit
from ..errors import FitError
from ..field import build_field
from ..geometry import matrix_to_rotvec, rotation_about, rotvecs_to_matrices_np
from ..hand import DOF_INDEX, FINGERS, N_DOF, HandModel
from .coverage import make_coverage
from .lm import curl_start, fit_lm, solve
from .pose import WRIST_R, WRIST_T
from .quality import Quality, assess
from .settings import FitSettings, LMSettings

__all__ = ["pca_hypotheses", "start_hypotheses", "restart_starts", "straightened_starts", "curled_starts",
           "refine_starts", "Located", "locate", "init_from_voxels"]

#: Centre of the flat hand's volume in the hand frame (mm), for placing the wrist.
_HAND_CENTROID = np.array([85.0, 8.0, -4.0])
#: LM steps of each hypothesis' short solve (at most the settings' own cap).
_INIT_STEPS = 15


def _principal_axes(vm):
    """Centroid (3,) and principal axes (3, 3) (columns, largest variance first) of a voxel
    model's voxel centres."""
    X = np.asarray(vm.centers(), np.float64)
    if len(X) < 10:
        raise FitError("cannot initialise from the voxel model: it has fewer than 10 voxels")
    c = X.mean(0)
    _, V = np.linalg.eigh(np.cov((X - c).T))
    return c, V[:, ::-1]


def _flat_start(R, c, model: HandModel) -> np.ndarray:
    """The flat hand (31,) whose hand frame has the axes ``R`` (columns: distal, radial,
    dorsal) and whose volume is centred at ``c``. (For a left hand the mirror acts in the
    hand frame, world = R M x, so the same R puts its distal axis and palm normal along x
    and z.)"""
    p = np.zeros(N_DOF, np.float32)
    p[WRIST_R] = matrix_to_rotvec(R)
    p[WRIST_T] = c - R @ (_HAND_CENTROID * model.shape.scale)
    return p


def pca_hypotheses(vm, model: HandModel) -> np.ndarray:
    """Four start poses (4, 31): flat fingers, wrist placed so the hand's long axis and
    palm normal follow the voxel model's first and last principal axes (both signs)."""
    c, V = _principal_axes(vm)
    out = []
    for s1 in (1.0, -1.0):
        for s3 in (1.0, -1.0):
            x, z = s1 * V[:, 0], s3 * V[:, 2]
            out.append(_flat_start(np.stack([x, np.cross(z, x), z], axis=1), c, model))
    return np.stack(out).astype(np.float32)


def start_hypotheses(vm, model: HandModel, *, turns: int = 4, curls=(0.0,)) -> np.ndarray:
    """``2 * turns * len(curls)`` starts (K, 31): the hand's distal axis along either
    direction of the voxel model's long axis, turned about it by ``k * 360° / turns``, the
    volume centred on the voxels' centroid, every flexion moved by each curl fraction of its
    upper limit (:func:`jaxhand.fit.lm.curl_start`)."""
    c, V = _principal_axes(vm)
    out = []
    for s1 in (1.0, -1.0):
        x = s1 * V[:, 0]
        R0 = np.stack([x, np.cross(V[:, 2], x), V[:, 2]], axis=1)
        for k in range(turns):
            flat = jnp.asarray(_flat_start(rotation_about(x, 2.0 * math.pi * k / turns) @ R0, c, model))
            out += [np.asarray(curl_start(model, flat, float(a))) for a in curls]
    return np.stack(out).astype(np.float32)


def restart_starts(pose, shift_mm: float) -> np.ndarray:
    """The restarts of a fit that is not good (``InitSettings.restart``): a flat hand at
    the fit's wrist ``pose[:6]`` and, where ``shift_mm`` > 0, at that wrist moved by
    ``±shift_mm`` along the hand's radial and distal axes (K, 31), K = 1 or 5. A palm a few
    mm or degrees off can settle the fingers one slot beside their places (a finger drawn
    where its neighbour is), a minimum that a flat hand at the same wrist falls into again;
    about a finger's width away the search starts on the other side of it."""
    pose = np.asarray(pose, np.float32)
    flat = np.zeros(N_DOF, np.float32)
    flat[WRIST_T], flat[WRIST_R] = pose[WRIST_T], pose[WRIST_R]
    out = [flat]
    if shift_mm > 0:
        R = rotvecs_to_matrices_np(pose[WRIST_R])
        for axis in (1, 0):  # radial, distal (the columns of the hand frame)
            for sign in (-1.0, 1.0):
                p = flat.copy()
                p[WRIST_T] += (sign * shift_mm * R[:, axis]).astype(np.float32)
                out.append(p)
    return np.stack(out)


#: A finger whose MP + PIP + DIP flexion is at least this (degrees) gets a straightened
#: restart.
STRAIGHTEN_MIN_DEG = 30.0


def _each_finger(pose, curled: bool, min_deg: float, flexions) -> np.ndarray:
    """``pose`` (float32) with one finger at a time whose MP + PIP + DIP flexion is at least
    ``min_deg`` (``curled``) or below it (not ``curled``) given the flexions
    ``flexions(indices)``, the rest kept (K, 31), K = 0-4."""
    pose = np.asarray(pose, np.float32)
    out = []
    for f in FINGERS:
        flex = [DOF_INDEX[f"{f}_{j}_flex"] for j in ("mp", "pip", "dip")]
        if (math.degrees(float(pose[flex].sum())) >= min_deg) == curled:
            p = pose.copy()
            p[flex] = flexions(flex)
            out.append(p)
    return np.stack(out) if out else np.zeros((0, N_DOF), np.float32)


def straightened_starts(pose, min_deg: float = STRAIGHTEN_MIN_DEG) -> np.ndarray:
    """Restarts of a fit that leaves a finger's silhouette unexplained: ``pose`` with one
    curled finger (MP + PIP + DIP flexion at least ``min_deg``) at a time straightened
    (its three flexions 0, its spread kept), the rest kept (K, 31), K = 0-4. A straight
    finger among curled ones can be fitted curled into the palm, and the search from a
    flat hand curls it again with its neighbours; from the fit with that finger straight
    it stays (docs/foreign_hands.md)."""
    return _each_finger(pose, True, min_deg, lambda flex: 0.0)


#: The curl of a straight finger's restart (:func:`curled_starts`): this fraction of each
#: of its flexions' upper limits.
CURL_FRACTION = 0.5


def curled_starts(pose, upper, min_deg: float = STRAIGHTEN_MIN_DEG, fraction: float = CURL_FRACTION) -> np.ndarray:
    """The mirror of :func:`straightened_starts`: ``pose`` with one straight finger (MP +
    PIP + DIP flexion below ``min_deg``) at a time curled (its three flexions ``fraction``
    of ``upper``, the model's limits (31,); its spread kept), the rest kept (K, 31), K =
    0-4. A curled finger among straight ones can be fitted straight, laid beside its
    neighbour where the silhouettes of the two overlap, and the search from a flat hand
    straightens it again; from the fit with that finger curled it curls into its place
    (docs/foreign_hands.md)."""
    upper = np.asarray(upper, np.float32)
    return _each_finger(pose, False, min_deg, lambda flex: fraction * upper[flex])


@top_level_jit(static_argnames=("settings",))
def refine_starts(model, field, starts, cover, settings: LMSettings):
    """Every start (K, 31) refined by ``settings.max_steps`` LM steps in one batch:
    ``(poses (K, 31), costs (K,))``. ``settings`` should free the wrist."""
    def one_start(p0):
        pose, _, tc, _, _, _ = solve(model, field, p0, p0, cover, settings, settings.max_steps)
        return pose, tc[-1]

    return jax.vmap(one_start)(starts)


class Located(NamedTuple):
    """A candidate start of :func:`locate`: the hand ``model`` (its side), the start
    ``pose`` (31,), its :class:`jaxhand.fit.quality.Quality` after the short solve (without
    the views' unexplained depth: the starts are ranked by the IoU), and the mean IoU of
    every start tried for that model (K,)."""

    model: HandModel
    pose: np.ndarray
    quality: Quality
    scores: np.ndarray


def locate(masks, cameras: Sequence[Camera], settings: FitSettings, models: Sequence[HandModel]) -> list:
    """The best starts over every hand model (one per candidate side), best first:
    ``settings.init.keep`` of them, and the best of each model that has none among those
    (a side is never left unfitted: with 3 views a mirrored hand's short solves can all
    score above the true side's best). Carve at ``settings.init.level``, refine
    :func:`start_hypotheses` by a short solve with the wrist free, score each by its
    silhouettes' mean IoU with ``masks``."""
    ini = settings.init
    vm = carve_with_room(np.asarray(masks), cameras, level=min(settings.level, ini.level), center=settings.center,
                         size=settings.size)
    field = build_field(vm)
    cover = make_coverage(masks, cameras, settings.center)
    lm = dataclasses.replace(settings.lm, freeze_wrist=False, max_steps=ini.steps, starts=((0.0, 0.0),), refine=())
    out = []
    for model in models:
        starts = start_hypotheses(vm, model, turns=ini.turns, curls=ini.curls)
        poses, costs = refine_starts(model, field, jnp.asarray(starts), cover, lm)
        poses, costs = np.asarray(poses), np.asarray(costs)
        # Ranked by the IoU only: the views' unexplained depth is left out (2-3 ms a start).
        qs = [assess(model, p, masks, cameras, ok=bool(np.isfinite(c)), thresholds=settings.quality, depth=False)
              for p, c in zip(poses, costs)]
        scores = np.array([q.iou_mean for q in qs])
        out += [Located(model, poses[k], qs[k], scores) for k in range(len(qs))]
    ranked = sorted(out, key=lambda c: -c.quality.iou_mean)
    kept = ranked[: ini.keep]
    for model in models:
        if not any(c.model is model for c in kept):
            kept.append(next(c for c in ranked if c.model is model))
    return kept


def init_from_voxels(vm, model: HandModel, field, lm_settings, coverage=None) -> np.ndarray:
    """The best of :func:`pca_hypotheses` after a short LM solve of each with the wrist
    free (31,)."""
    hyp = pca_hypotheses(vm, model)
    s = dataclasses.replace(lm_settings, freeze_wrist=False, max_steps=min(_INIT_STEPS, lm_settings.max_steps))
    best, best_cost = None, np.inf
    for h in hyp:
        r = fit_lm(model, field, h, s, coverage=coverage)
        cost = r.final_cost() if r.ok else np.inf
        if cost < best_cost:
            best, best_cost = np.asarray(r.pose), cost
    return best if best is not None else hyp[0]
