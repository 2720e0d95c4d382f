"""One frame end to end: masks -> carve -> field -> fit, with per-stage timings.

What it holds: :func:`fit_frame` (what the CLI and the shape calibration's pose refits
call for one frame: with a start pose, or finding the hand base and side itself, and
always with the quality report), :func:`hands_for` (the model(s) of a side setting),
:func:`check_drop_views` (the views to leave out are cameras), :func:`carve_and_field` (the
carve and field stages, timed; the tracker calls it per frame) and :func:`hand_centre` (where a field's crop is centred).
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
from ..carve import carve_with_room
from ..carve.consistency import view_consistency
from ..errors import CarveError, FitError
from ..field import build_field
from ..hand import HandModel, default_hand, mirror_hand, skin
from ..cpu_options import FITTER_OPTIONS
from ..parallel import thread_map
from ..program_cache import cached_jit
from .coverage import make_coverage
from .init import curled_starts, locate, restart_starts, straightened_starts
from .lm import fit_lm
from .paper import fit_paper
from .pose import check_pose
from .quality import assess, deep_views, with_ambiguity
from .result import FitResult, batch_fingertips
from .settings import METHODS, FitSettings, needs_coverage

__all__ = ["FitSettings", "fit_frame", "hands_for", "check_drop_views", "carve_and_field", "hand_centre", "METHODS",
           "elapsed_ms"]


@cached_jit(cpu_options=FITTER_OPTIONS)
def hand_centre(model, pose):
    """Mean of the posed hand's vertices (3,) (mm): where the field's crop is centred."""
    return jnp.mean(skin(model, pose), axis=0)


def elapsed_ms(t0: float) -> float:
    """Milliseconds since ``t0`` (a ``time.perf_counter()`` reading)."""
    return (time.perf_counter() - t0) * 1000.0


def carve_and_field(masks, cameras: Sequence[Camera], settings: FitSettings, *, center=None, carved=None):
    """Carve ``masks`` and build the field, timed: ``(voxel_model, field, {"carve": ms,
    "field": ms})``. ``center``: where to centre the field's crop (the expected hand
    centre, :func:`hand_centre` of the start pose), so that a forearm in the silhouettes
    runs off the crop's border instead of pulling the crop off the fingers; ``None``: the
    voxel model's bounding box. ``carved``: ``(voxel_model, ms)`` of these masks carved
    already with the settings' level and workspace (the view check's), used instead."""
    vm, t_carve = carved if carved is not None else _timed_carve(masks, cameras, settings)
    t0 = time.perf_counter()
    field = build_field(vm, level=settings.field_level, center=center, near=settings.field_near)
    jax.block_until_ready(field)
    return vm, field, {"carve": t_carve, "field": elapsed_ms(t0)}


def _timed_carve(masks, cameras, settings: FitSettings, allow_empty: bool = False):
    """``(voxel_model, ms)``: ``masks`` carved at the settings' level and workspace, with
    more room after an octree overflow (:func:`jaxhand.carve.carve_with_room`: a fit has
    no capacity to ask its user for; two nearly parallel views of a flat hand overflow
    the default)."""
    t0 = time.perf_counter()
    vm = carve_with_room(np.asarray(masks), cameras, level=settings.level, center=settings.center,
                         size=settings.size, allow_empty=allow_empty)
    jax.block_until_ready(vm)
    return vm, elapsed_ms(t0)


def hands_for(settings: FitSettings, model: HandModel | None = None) -> list[HandModel]:
    """The hand model(s) a fit tries: ``model`` (default: the default right hand) on the side
    ``settings.side`` asks for (mirrored when the model is of the other side; ``None``: as it
    is), or the model and its mirror image for ``"auto"``."""
    base = model or default_hand()
    if settings.side == "auto":
        return [base, mirror_hand(base)]
    return [base if settings.side in (None, base.side) else mirror_hand(base)]


_FLAG_RANK = {"good": 0, "doubtful": 1, "failed": 2}


def _better(a: FitResult, b: FitResult | None) -> bool:
    """Whether ``a`` explains the silhouettes better than ``b`` (flag first, then mean IoU)."""
    if b is None:
        return True
    qa, qb = a.quality, b.quality
    return (_FLAG_RANK[qa.flag], -qa.iou_mean) < (_FLAG_RANK[qb.flag], -qb.iou_mean)


def fit_frame(masks, cameras: Sequence[Camera], init_pose=None, settings: FitSettings = FitSettings(), *,
              model: HandModel | None = None, time_silhouettes_ms: float = 0.0,
              located: Sequence | None = None) -> tuple[FitResult, object]:
    """Fit one frame: carve ``masks`` (N, H, W), build the field, run the method, and say how
    far the result can be trusted. Returns ``(result, voxel_model)``; ``result.time_ms``
    holds ``silhouettes``, ``views`` (the view check), ``init``, ``carve``, ``field``,
    ``coverage`` (the silhouettes' contours and distance images), ``fit``, ``quality`` and
    ``total`` in ms; ``result.quality`` the :class:`jaxhand.fit.quality.Quality` (per-view IoU, the
    flag); ``result.side`` the side fitted.

    ``init_pose`` (31,): the start (its wrist is kept when the settings freeze it; where the
    wrist is free and the fit from it does not explain the silhouettes well, the global
    initialisation is tried too); ``None``: the hand base is unknown,
    :func:`jaxhand.fit.init.locate` finds it (and the wrist is fitted). ``settings.side``: the model's side, or ``"auto"``: both sides are fitted and
    the one whose silhouettes agree better with the masks is kept. ``model``: the hand (e.g.
    a profile's; mirrored for the other side), default the default hand. ``located``: what
    :func:`jaxhand.fit.init.locate` gave for these masks, cameras, settings and hands
    already (a caller that needs the located starts too), used instead of locating
    again while every view is kept.

    A fit that ends with NaN is returned flagged (``ok`` false, status ``nan``, quality
    ``failed``), never silently; an unusable frame (empty masks, hand outside the
    workspace) raises a :class:`jaxhand.JaxhandError`.
    """
    masks = masks_all = np.asarray(masks)
    cameras_all = list(cameras)
    hands = hands_for(settings, model)
    times = {"silhouettes": float(time_silhouettes_ms), "views": 0.0, "init": 0.0, "fit": 0.0, "quality": 0.0}
    masks, cameras, cons, dropped, carved = _checked_views(masks_all, cameras_all, settings, times)
    wrist_free = settings.lm.freeze_wrist is False if settings.method == "lm" else not settings.paper.freeze_wrist
    known = located if located is not None and len(cameras) == len(cameras_all) else None
    if init_pose is None:
        starts = _starts_of(known) if known is not None else _located(masks, cameras, settings, hands, times)
        settings = _free_wrist(settings)
    else:
        p0 = check_pose(init_pose, "init_pose")
        starts = [(h, p0) for h in hands]
    centre = hand_centre(starts[0][0], jnp.asarray(starts[0][1]))
    vm, field, t = carve_and_field(masks, cameras, settings, center=centre, carved=carved)
    times.update(t)
    t0 = time.perf_counter()
    cov = make_coverage(masks, cameras, settings.center) if (
        settings.method == "lm" and needs_coverage("lm", settings.lm)) else None
    times["coverage"] = elapsed_ms(t0)
    pool: list = []  # every fit of the frame, for its ambiguity
    best = _fit_starts(starts, field, cov, masks, cameras, settings, times, cons, pool)
    located = init_pose is None
    if init_pose is not None and wrist_free and best.quality.flag != "good":
        # A start that does not explain the silhouettes (turned end for end, mirrored, far
        # off): where the wrist may move, the global initialisation gets its chance too.
        alt_starts = _starts_of(known) if known is not None else _located(masks, cameras, settings, hands, times)
        alt = _fit_starts(alt_starts, field, cov, masks, cameras, settings, times, cons, pool)
        located = _better(alt, best)
        best = alt if located else best
    if located and settings.init.restart and best.quality.flag != "good":
        best = _restarted(best, hands, field, cov, masks, cameras, settings, times, cons, pool)
    elif located and settings.init.recheck and best.quality.flag == "good":
        best = _restarted(best, hands, field, cov, masks, cameras, settings, times, cons, pool, shift_mm=0.0)
    late = [c for c in best.quality.disagreeing if c not in dropped]
    if settings.drop_disagreeing and late and len(cameras) - len(late) >= 2:
        # A view the fitted model explains far worse than the others (a mask of another frame
        # carves little away, so only the fit shows it): fit again without it.
        again = dataclasses.replace(settings, check_views=False, drop_views=tuple(dropped) + tuple(late))
        best, vm = fit_frame(masks_all, cameras_all, init_pose, again, model=model,
                             time_silhouettes_ms=time_silhouettes_ms)
        t = {k: v + (0.0 if k in ("silhouettes", "total") else times.get(k, 0.0)) for k, v in best.time_ms.items()}
        t["total"] = sum(v for k, v in t.items() if k != "total")
        return dataclasses.replace(best, consistency=cons, quality=_with_notes(best.quality, late), time_ms=t), vm
    best = _ambiguous(best, pool, hands, settings)
    times["total"] = sum(times.values())
    return dataclasses.replace(best, time_ms=times, consistency=cons, dropped=dropped), vm


def _hand_of(hands, res: FitResult) -> HandModel:
    """The model of ``hands`` that ``res`` was fitted with (its side; the first where none is)."""
    return next((h for h in hands if h.side == res.side), hands[0])


def _ambiguous(best: FitResult, pool, hands, settings: FitSettings) -> FitResult:
    """``best`` with its quality told how ambiguous the frame is
    (:func:`jaxhand.fit.quality.with_ambiguity`): the fingertips of the frame's other fits
    (``pool``) that explain the silhouettes about as well, against ``best``'s."""
    th = settings.quality
    others = [r for r in pool if r is not best and r.quality is not None and r.quality.flag != "failed"
              and r.quality.iou_mean >= best.quality.iou_mean - th.ambiguous_iou]
    if not others or best.quality.flag == "failed":
        return best

    def tips(r):  # one program for every fit: poses (1, 31)
        return np.asarray(batch_fingertips(_hand_of(hands, r), jnp.asarray(r.pose, jnp.float32)[None])[0], np.float64)

    q = with_ambiguity(best.quality, tips(best), [(r.quality.iou_mean, tips(r)) for r in others], th)
    return dataclasses.replace(best, quality=q)


def _with_notes(q, views):
    """``q`` with ``views`` named disagreeing (and the flag at best doubtful)."""
    notes = tuple(f"view {c!r} disagreed with the fitted model and was left out" for c in views)
    return dataclasses.replace(q, flag="failed" if q.flag == "failed" else "doubtful", reasons=q.reasons + notes,
                               disagreeing=tuple(q.disagreeing) + tuple(views))


def check_drop_views(drop_views, names) -> None:
    """A :class:`FitError` for the first view to leave out (``FitSettings.drop_views``,
    ``--drop-view``) that is not one of the camera ``names``."""
    unknown = [v for v in drop_views if v not in names]
    if unknown:
        raise FitError(f"no camera {unknown[0]!r} to leave out; the cameras are {list(names)}",
                       cli_hint=f"--drop-view {unknown[0]}: give one of those")


def _checked_views(masks, cameras, settings: FitSettings, times):
    """The views' agreement (when ``settings.check_views``) and the views the fit keeps:
    ``(masks, cameras, consistency or None, dropped names, carved)``. The check reads the
    count of every view's hull from the fit's own carve (made here, with empty results
    allowed); ``carved`` is that ``(voxel_model, ms)`` where the fit can use it (no view
    dropped, none empty, a non-empty model), else ``None`` (the fit carves, and raises what
    a carve raises)."""
    t0 = time.perf_counter()
    names = [c.name for c in cameras]
    check_drop_views(settings.drop_views, names)
    cons, carved = None, None
    if settings.check_views and len(cameras) >= 3:
        try:
            vm, t_carve = _timed_carve(masks, cameras, settings, allow_empty=True)
        except CarveError:  # e.g. an overflow at the fit's level: the check carves its own, coarser
            vm = None
        cons = view_consistency(masks, cameras, level=min(settings.level, 6), center=settings.center,
                                size=settings.size, full=vm)
        if vm is not None and vm.n_occupied > 0 and all(np.any(m) for m in masks):
            carved = (vm, t_carve)
            t0 += t_carve / 1000.0  # the fit's own carve: timed as carving, not as the check
    drop = set(settings.drop_views) | (set(cons.disagreeing) if cons is not None and settings.drop_disagreeing
                                       else set())
    times["views"] += elapsed_ms(t0)
    if not drop:
        return masks, cameras, cons, (), carved
    keep = [i for i, n in enumerate(names) if n not in drop]
    if len(keep) < 2:
        raise FitError(f"dropping the views {sorted(drop)} leaves {len(keep)} of {len(names)}; a fit needs two")
    return masks[keep], [cameras[i] for i in keep], cons, tuple(n for n in names if n in drop), None


def _free_wrist(settings: FitSettings) -> FitSettings:
    return dataclasses.replace(settings, lm=dataclasses.replace(settings.lm, freeze_wrist=False),
                               paper=dataclasses.replace(settings.paper, freeze_wrist=False))


def _starts_of(located) -> list:
    """``[(hand, pose), ...]`` of :func:`jaxhand.fit.init.locate`'s candidates."""
    return [(c.model, c.pose) for c in located]


def _located(masks, cameras, settings, hands, times) -> list:
    """The global initialisation's starts ``[(hand, pose), ...]``, timed into ``times``."""
    t0 = time.perf_counter()
    out = _starts_of(locate(masks, cameras, settings, hands))
    times["init"] += elapsed_ms(t0)
    return out


def _restarted(best: FitResult, hands, field, cov, masks, cameras, settings: FitSettings, times, cons,
               pool=None, shift_mm=None) -> FitResult:
    """``best`` fitted again from :func:`jaxhand.fit.init.restart_starts` (a flat hand at
    its own fitted wrist, and moved a finger's width each way): the located starts' palm
    can be a few mm off, and the fingers' search from it then settles a digit in its
    neighbour's place. Where the best of those still leaves a finger's silhouette out
    (:func:`jaxhand.fit.quality.deep_views`), also from
    :func:`jaxhand.fit.init.straightened_starts`. The fit that explains the silhouettes
    best (:func:`_better`). ``shift_mm``: the restarts' shift instead of the settings' (0:
    the flat hand alone, the recheck of a good fit); ``pool`` collects every fit."""
    hand = _hand_of(hands, best)

    def better_from(best, poses):  # the better of ``best`` and the fits from ``poses`` (K, 31)
        if not len(poses):
            return best
        again = _fit_starts([(hand, p) for p in poses], field, cov, masks, cameras, settings, times, cons, pool)
        return again if _better(again, best) else best

    shift = settings.init.restart_shift_mm if shift_mm is None else shift_mm
    best = better_from(best, restart_starts(best.pose, shift))
    if deep_views(best.quality.views, settings.quality):
        # Part of a finger's silhouette is left out in several views: the fit with each
        # curled finger straightened in turn (a straight finger among curled ones).
        best = better_from(best, straightened_starts(best.pose))
    if shift_mm is None and settings.init.curl and best.quality.flag == "doubtful":
        # Still doubtful: the fit with each straight finger curled in turn (a curled finger
        # laid straight beside its neighbour, whose silhouette hides it). Not a failed one:
        # its hand is wrong as a whole, which no finger's curl mends.
        best = better_from(best, curled_starts(best.pose, hand.upper))
    return best


def _fit_starts(starts, field, cov, masks, cameras, settings: FitSettings, times, cons=None,
                pool=None) -> FitResult:
    """The method from every ``(hand, start)``; the fit that explains the silhouettes best,
    with its quality report (every fit, rated, is appended to ``pool`` where given). The
    fits run side by side (:func:`jaxhand.parallel.thread_map`; the quality reports, NumPy
    and OpenCV work, one after the other); the wall times of
    both are added into ``times``. The best is chosen in the starts' order, so the threads
    change no result."""

    def fit(item):
        hand, p0 = item
        if settings.method == "paper":
            res = fit_paper(hand, field, p0, settings.paper)
        else:
            res = fit_lm(hand, field, p0, settings.lm, coverage=cov)
        jax.block_until_ready(res.pose)
        return res

    def rated(item):
        (hand, _), res = item
        q = assess(hand, np.asarray(res.pose), masks, cameras, ok=bool(res.ok), thresholds=settings.quality,
                   consistency=cons)
        return dataclasses.replace(res, quality=q, side=hand.side)

    t0 = time.perf_counter()
    results = thread_map(fit, starts, key=("fit_frame", settings.method, settings, np.shape(masks)))
    times["fit"] += elapsed_ms(t0)
    t0 = time.perf_counter()
    results = [rated(item) for item in zip(starts, results)]
    times["quality"] += elapsed_ms(t0)
    if pool is not None:
        pool.extend(results)
    best = None
    for res in results:
        if _better(res, best):
            best = res
    return best
