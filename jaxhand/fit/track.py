"""Tracking over a sequence: each frame starts from the previous result (warm start), a
temporal smoothness term pulls toward it, and a lost track (inside rate or cost past a
threshold, or a jump) is re-initialised by the multi-start solve."""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable

import numpy as np

from ..hand import HandModel
from .api import FitSettings, fit_frame
from .common import LMSettings

__all__ = ["TrackSettings", "track"]


@dataclasses.dataclass(frozen=True)
class TrackSettings:
    """``smooth``: weight of the temporal term (per degree of change from the previous
    frame; it replaces the start prior); ``steps``: LM steps per warm-started frame;
    ``lost_inside``: a frame whose inside rate falls below this is lost; ``lost_cost``: or
    whose final cost exceeds this multiple of the running median; ``lost_jump_deg``: or
    whose largest joint change exceeds this; ``free_wrist``: fit the wrist too (on by
    default: a tracked hand moves)."""

    smooth: float = 0.1
    steps: int = 10
    lost_inside: float = 0.97
    lost_cost: float = 4.0
    lost_jump_deg: float = 35.0
    free_wrist: bool = True


def track(frames: Iterable, cameras, init_pose, settings: FitSettings = FitSettings(),
          tsettings: TrackSettings = TrackSettings(), *, model: HandModel | None = None,
          on_frame: Callable | None = None):
    """Fit ``frames`` (an iterable of ``(name, masks)``) in order. The first frame (and
    every lost one) is fitted with ``settings`` (its multi-start LM) from ``init_pose`` or
    the last good pose; the others warm-start from the previous pose with a single start.
    Returns a list of ``(name, FitResult, reinitialised: bool)``."""
    lm_full = dataclasses.replace(settings.lm, freeze_wrist=not tsettings.free_wrist)
    lm_warm = dataclasses.replace(lm_full, starts=(0.0,), max_steps=tsettings.steps,
                                  w_prior=tsettings.smooth)
    full = dataclasses.replace(settings, method="lm", lm=lm_full)
    warm = dataclasses.replace(settings, method="lm", lm=lm_warm)
    out, prev, costs = [], None, []
    for name, masks in frames:
        reinit = prev is None
        if not reinit:
            res, _ = fit_frame(masks, cameras, prev, warm, model=model)
            cost = float(res.trace_cost[-1])
            jump = np.degrees(np.abs(np.asarray(res.pose)[6:] - prev[6:])).max()
            lost = (not res.ok or float(res.inside_rate) < tsettings.lost_inside
                    or (len(costs) >= 3 and cost > tsettings.lost_cost * np.median(costs[-20:]))
                    or jump > tsettings.lost_jump_deg)
            if lost:
                reinit = True
        if reinit:
            start = np.asarray(init_pose if prev is None else prev, np.float32)
            res, _ = fit_frame(masks, cameras, start, full, model=model)
        else:
            costs.append(cost)
        prev = np.asarray(res.pose, np.float32)
        out.append((name, res, reinit))
        if on_frame is not None:
            on_frame(name, res, reinit)
    return out
