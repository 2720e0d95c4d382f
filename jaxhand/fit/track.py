"""Tracking over a sequence: each frame starts from the previous result (warm start), a
temporal smoothness term pulls toward it, and a lost track is re-initialised.

A warm-started frame is a short multi-hypothesis LM solve around the previous pose: the
previous pose itself and every digit's flexion moved ``±curl`` of its range (the
``LMSettings.starts`` machinery of :mod:`jaxhand.fit.lm`), solved in one batch for
``hyp_steps`` steps; each digit keeps the hypothesis that explains its own data best, and
the combination is polished for ``steps`` steps. A single start is not enough: between
two frames of a closing hand the hull allows a finger to follow by flexing its MP joint
instead of its PIP/DIP, and a single local solve takes that valley and drifts further
every frame (docs/tracking.md has the measurements).

A frame is *lost* when the fit ended in NaN, its inside rate fell below ``lost_inside``,
its cost exceeded ``lost_cost`` times the running median of the tracked frames, or a
finger joint jumped more than ``lost_jump_deg``. A lost frame (and the first one) is
re-initialised by the full multi-start solve from flat fingers at the last wrist pose; if
that is still lost, also from the voxel model's principal axes
(:func:`jaxhand.fit.init.init_from_voxels`), keeping the lower cost.

Carving and the distance field of the next frames run in a background thread while the
current frame is fitted (``prefetch``), so the stages overlap where cores are free.

What it holds: :func:`track`, :class:`TrackFrame` and the lost-track test. The settings
(:class:`TrackSettings`) are in :mod:`jaxhand.fit.settings` (re-exported here); each
frame's fit is :func:`jaxhand.fit.lm.fit_lm`.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Callable, Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..hand import HandModel, default_hand
from .api import carve_and_field, elapsed_ms, hand_centre
from .coverage import make_coverage
from .init import init_from_voxels
from .lm import fit_lm
from .pose import FINGER_SLICE, WRIST_SLICE, check_pose
from .result import FitResult
from .settings import FitSettings, TrackSettings, needs_coverage

__all__ = ["TrackSettings", "TrackFrame", "track"]


class TrackFrame(NamedTuple):
    """One tracked frame: ``name``, the ``result`` (:class:`FitResult`, ``time_ms`` per
    stage), ``reinitialised`` (the full solve ran: first frame or lost track) and
    ``reason`` (why the warm fit was judged lost: ``"first"``, ``"nan"``, ``"inside"``,
    ``"cost"``, ``"jump"``; empty when tracked)."""

    name: str
    result: FitResult
    reinitialised: bool
    reason: str


class _Prepared(NamedTuple):
    name: str
    masks: np.ndarray
    vm: object
    field: object
    times: dict


def _prepare(item, cameras, settings: FitSettings, center) -> _Prepared:
    name, masks, *rest = item
    t_sil = float(rest[0]) if rest else 0.0
    masks = np.asarray(masks)
    vm, field, t = carve_and_field(masks, cameras, settings, center=center)
    return _Prepared(name, masks, vm, field, {"silhouettes": t_sil, **t})


def _prepared_frames(frames, cameras, settings, ahead: int, center=None):
    """The frames carved and with their fields, in order; ``ahead`` frames are prepared in
    one background thread while the caller fits (the iterable is consumed in that thread)."""
    it = iter(frames)
    if ahead <= 0:
        for item in it:
            yield _prepare(item, cameras, settings, center)
        return
    done = object()

    def nxt():
        item = next(it, done)
        return done if item is done else _prepare(item, cameras, settings, center)

    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="jaxhand-track") as ex:
        queue = [ex.submit(nxt) for _ in range(ahead)]
        while True:
            p = queue.pop(0).result()
            if p is done:
                return
            queue.append(ex.submit(nxt))
            yield p


def track(frames: Iterable, cameras, init_pose, settings: FitSettings = FitSettings(),
          tsettings: TrackSettings = TrackSettings(), *, model: HandModel | None = None,
          on_frame: Callable[[TrackFrame], None] | None = None) -> list[TrackFrame]:
    """Fit ``frames`` in order: an iterable of ``(name, masks)`` or ``(name, masks,
    silhouettes_ms)``, masks (N, H, W) per frame. The first frame (and every lost one) is
    fitted with the full multi-start LM of ``settings.lm`` from ``init_pose`` (31,) (later:
    flat fingers at the last wrist pose); the others warm-start from the previous pose
    (see the module). Always the ``lm`` method. Returns one :class:`TrackFrame` per frame;
    ``on_frame`` is called with each as soon as it is fitted."""
    model = model or default_hand()
    pose0 = np.asarray(check_pose(init_pose, "init_pose"), np.float32)
    ts = tsettings
    lm_full = dataclasses.replace(settings.lm, freeze_wrist=not ts.free_wrist)
    starts = (0.0, ts.curl, -ts.curl) if ts.curl > 0 else (0.0,)
    lm_warm = dataclasses.replace(lm_full, starts=starts, refine=(), start_steps=ts.hyp_steps, max_steps=ts.steps,
                                  w_prior=ts.smooth)
    need_cov = needs_coverage("lm", settings.lm)
    out: list[TrackFrame] = []
    prev, costs = None, []
    # Every frame's crop is centred on the start pose's hand (a sequence's hand moves a
    # few cm; the crop is 384 mm): a forearm in the silhouettes runs off its border.
    centre = hand_centre(model, jnp.asarray(pose0))
    for p in _prepared_frames(frames, cameras, settings, ts.prefetch, centre):
        t0 = time.perf_counter()
        cov = make_coverage(p.masks, cameras, settings.center) if need_cov else None
        reason = "first" if prev is None else ""
        if prev is not None:
            res = fit_lm(model, p.field, prev, lm_warm, coverage=cov)
            reason = _lost(res, prev, costs, ts)
        if reason:
            res = _reinit(model, p, prev, pose0, lm_full, cov, ts)
        else:
            costs.append(float(res.trace_cost[-1]))
        jax.block_until_ready(res.pose)
        times = dict(p.times, fit=elapsed_ms(t0))
        times["total"] = sum(times.values())
        res = dataclasses.replace(res, time_ms=times)
        prev = np.asarray(res.pose, np.float32)
        frame = TrackFrame(p.name, res, bool(reason), reason)
        out.append(frame)
        if on_frame is not None:
            on_frame(frame)
    return out


def _lost(res: FitResult, prev, costs, ts: TrackSettings) -> str:
    if not res.ok:
        return "nan"
    if float(res.inside_rate) < ts.lost_inside:
        return "inside"
    if len(costs) >= 3 and float(res.trace_cost[-1]) > ts.lost_cost * float(np.median(costs[-20:])):
        return "cost"
    if np.degrees(np.abs(np.asarray(res.pose)[FINGER_SLICE] - prev[FINGER_SLICE])).max() > ts.lost_jump_deg:
        return "jump"
    return ""


def _reinit(model, p: _Prepared, prev, pose0, lm_full, cov, ts: TrackSettings) -> FitResult:
    """The full multi-start solve from flat fingers at the last wrist pose (``pose0`` on
    the first frame); if still below ``lost_inside``, also from the voxel model."""
    if prev is None:
        start = pose0
    else:
        start = np.zeros_like(prev)
        start[WRIST_SLICE] = prev[WRIST_SLICE]
    res = fit_lm(model, p.field, start, lm_full, coverage=cov)
    if prev is not None and (not res.ok or float(res.inside_rate) < ts.lost_inside) and ts.free_wrist:
        alt = fit_lm(model, p.field, init_from_voxels(p.vm, model, p.field, lm_full, coverage=cov),
                     lm_full, coverage=cov)
        if alt.ok and (not res.ok or float(alt.trace_cost[-1]) < float(res.trace_cost[-1])):
            res = alt
    return res
