"""How far a fit can be trusted: the fitted model's silhouettes against the masks.

Per view, the posed model is rendered (:func:`jaxhand.render.rasterize`) and
compared with the mask: ``iou`` (intersection over union), ``unexplained`` (the fraction of
the mask the model leaves uncovered), ``excess`` (the fraction of the model's silhouette
outside the mask) and ``unexplained_mm`` (how far the mask reaches beyond the model: the
depth of its largest uncovered part, in mm at the hand; a finger the fit left out or
curled away leaves a part as long as that finger, which the fractions hardly show). A
forearm in the masks is not the hand's business: the pixels the model's forearm stub
covers (:mod:`jaxhand.hand.forearm`, rigid with the wrist) are left out of all four. The frame's ``flag`` is

* ``failed``: the fit ended in NaN, some view's IoU is below ``failed_iou`` or some view
  leaves more than ``failed_unexplained`` of its mask unexplained (a flipped, mirrored or
  lost hand: the silhouettes are not explained);
* ``doubtful``: the mean IoU is below ``good_iou``, or some view leaves more than
  ``doubtful_unexplained`` of its mask unexplained or has an IoU below ``doubtful_iou``,
  or two views (every view, with fewer) leave a part of their masks deeper than
  ``doubtful_unexplained_mm`` unexplained (a finger or a view the model does not explain:
  one view alone may see a part of a foreign hand's palm that the model lacks), or the
  frame is *ambiguous*: another of its fits (another start, side or restart) explains the
  silhouettes about as well, its mean IoU within ``ambiguous_iou``, with the fingertips
  more than ``doubtful_ambiguity_mm`` away (:func:`with_ambiguity`; a fist's MP/PIP split
  or its thumb);
* ``good`` otherwise.

The thresholds (:class:`jaxhand.fit.settings.QualityThresholds`) are measured on the foreign-hand benchmark
(``benchmarks/foreign.py``, docs/foreign_hands.md): good fits of hands that are not
jaxhand's mesh, and deliberately flipped or mirrored ones. Rendering runs at every
``step``-th pixel centre (default 2: 320 x 240 of a 640 x 480 view; model and mask are
sampled at the same centres).

What it holds: :class:`ViewAgreement`, :class:`Quality`, :func:`view_agreement`,
:func:`deep_views` (the finger-left-out rule), :func:`assess` and :func:`with_ambiguity`. What it does not: the
thresholds (:class:`QualityThresholds`, in :mod:`jaxhand.fit.settings`), the fitting
itself, or the checks of the input masks (:mod:`jaxhand.silhouette`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import numpy as np

from ..camera import Camera, project_numpy
from ..errors import FitError
from ..hand import HandModel
from ..render import forearm_stub, posed_vertices, rasterize
from .coverage import mm_per_px
from .settings import QualityThresholds

__all__ = ["ViewAgreement", "Quality", "QUALITY_FLAGS", "view_agreement", "deep_views", "assess"]

QUALITY_FLAGS = ("good", "doubtful", "failed")


@dataclasses.dataclass(frozen=True)
class ViewAgreement:
    """One view's agreement of the fitted model with its mask (fractions)."""

    camera: str
    iou: float
    unexplained: float
    excess: float
    unexplained_mm: float = 0.0


@dataclasses.dataclass(frozen=True)
class Quality:
    """A frame's quality: ``flag`` (good / doubtful / failed), the per-view agreement, the
    mean IoU, the ``reasons`` for a flag other than good, and the views that disagree with
    the others (before the fit, :mod:`jaxhand.carve.consistency`; after it, a view the
    fitted model explains far worse than the rest)."""

    flag: str
    views: tuple
    iou_mean: float
    reasons: tuple = ()
    disagreeing: tuple = ()
    ambiguity_mm: float = 0.0

    @property
    def iou_min(self) -> float:
        return min((v.iou for v in self.views), default=0.0)

    def to_dict(self) -> dict:
        """The result file's ``quality`` object."""
        return {"flag": self.flag, "iou_mean": round(self.iou_mean, 4), "iou_min": round(self.iou_min, 4),
                "unexplained_max": round(max((v.unexplained for v in self.views), default=1.0), 4),
                "reasons": list(self.reasons), "disagreeing_views": list(self.disagreeing),
                "unexplained_mm_max": round(max((v.unexplained_mm for v in self.views), default=0.0), 1),
                "ambiguity_mm": round(self.ambiguity_mm, 1),
                "views": {v.camera: {"iou": round(v.iou, 4), "unexplained": round(v.unexplained, 4),
                                     "excess": round(v.excess, 4), "unexplained_mm": round(v.unexplained_mm, 1)}
                          for v in self.views}}


def _silhouettes(verts, faces, cameras, step: int) -> np.ndarray:
    """(N, H', W') bool: the mesh rendered at every ``step``-th pixel centre of each view
    (pixel ``(i, j)`` is the camera's ``(step*i, step*j)``)."""
    out = []
    for cam in cameras:
        uv, z = project_numpy(cam, verts)
        if np.any(z <= 1.0):
            raise FitError(f"camera {cam.name!r}: part of the fitted hand is behind the camera")
        out.append(rasterize(uv / step, faces, -(-cam.width // step), -(-cam.height // step)) > 0)
    return np.stack(out)


#: The depth of a view's unexplained part is the ``UNEXPLAINED_RANK``-th largest distance
#: of an uncovered mask pixel (at the sampled centres) from the model's silhouette, so that
#: a few stray pixels of a mask do not count; distances are followed inside the mask
#: (geodesic) and capped at ``UNEXPLAINED_CAP_MM``.
UNEXPLAINED_RANK = 8
UNEXPLAINED_CAP_MM = 40.0
_SQUARE = np.ones((3, 3), np.uint8)
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _unexplained_mm(mask, hand, stub, mm_px: float) -> float:
    """How deep the mask's largest part that the model leaves uncovered is (mm): the
    ``UNEXPLAINED_RANK``-th largest distance of an uncovered mask pixel from the hand's
    silhouette, along paths inside the mask (the hand grown one sampled pixel at a time
    within ``mask | hand``, cross and square steps in turn: an octagonal distance within
    8 % of the straight one; a larger step would jump the gap between two fingers),
    capped at ``UNEXPLAINED_CAP_MM``. Inside the mask, a finger left
    out beside its neighbour is as deep as it is long, not as far as the neighbour is
    wide. A pixel nearer the forearm stub than the hand (straight distance: the forearm
    beyond the stub's end, where a capture's arm runs on) is left out."""
    free = mask & ~hand & ~stub
    if np.count_nonzero(free) < UNEXPLAINED_RANK or not hand.any():
        return 0.0
    # Everything within the box of mask and hand (and a margin for the stub's distance).
    x, y, w, h = cv2.boundingRect((mask | hand).astype(np.uint8))
    m = 8
    box = np.s_[max(y - m, 0):y + h + m, max(x - m, 0):x + w + m]
    hand, stub, free, allowed = hand[box], stub[box], free[box], (mask | hand)[box].astype(np.uint8)
    d_hand = cv2.distanceTransform((~hand).astype(np.uint8), cv2.DIST_L2, 5)
    left = free  # the pixels that count, not yet reached by the grown hand
    if stub.any():
        left = free & (d_hand <= cv2.distanceTransform((~stub).astype(np.uint8), cv2.DIST_L2, 5))
    if np.count_nonzero(left) < UNEXPLAINED_RANK:
        return 0.0
    reach = hand.astype(np.uint8)
    size = int(np.count_nonzero(reach))
    n_max = int(np.ceil(UNEXPLAINED_CAP_MM / mm_px))
    for n in range(1, n_max + 1):
        reach = cv2.dilate(reach, _CROSS if n % 2 else _SQUARE) & allowed
        grown = int(np.count_nonzero(reach))
        if grown == size:
            # What is left lies in a part of the mask apart from the hand: its straight distance.
            d = d_hand[left]
            return min(UNEXPLAINED_CAP_MM, float(np.partition(d, d.size - UNEXPLAINED_RANK)[d.size - UNEXPLAINED_RANK])
                       * mm_px)
        size = grown
        left &= reach == 0
        if np.count_nonzero(left) < UNEXPLAINED_RANK:
            return min(UNEXPLAINED_CAP_MM, n * mm_px)
    return UNEXPLAINED_CAP_MM


def view_agreement(model: HandModel, pose, masks, cameras: Sequence[Camera], *, step: int = 2,
                   forearm: bool = True, depth: bool = True) -> tuple:
    """Per view the :class:`ViewAgreement` of the model at ``pose`` (31,) with ``masks``
    (N, H, W); ``forearm``: leave out the pixels of the model's forearm stub (and, for
    ``unexplained_mm``, those nearer the stub than the hand); ``depth=False``: leave
    ``unexplained_mm`` at 0 (for a caller that reads the IoU only: 2-3 ms less)."""
    masks = np.asarray(masks)
    if masks.ndim != 3 or len(masks) != len(cameras):
        raise FitError(f"view_agreement: masks must be (N, H, W) for the {len(cameras)} cameras, got {masks.shape}")
    pose = np.asarray(pose, np.float64)
    verts = posed_vertices(model, pose)
    hand = _silhouettes(verts, model.faces, cameras, step)
    if forearm:
        stub = _silhouettes(*forearm_stub(model, pose), cameras, step) & ~hand
        stub = np.stack([cv2.dilate(s.astype(np.uint8), _SQUARE) > 0 for s in stub]) & ~hand
    else:
        stub = np.zeros_like(hand)
    mm_px = step * np.asarray(mm_per_px(cameras, np.asarray(verts, np.float64).mean(axis=0)), np.float64)
    out = []
    for c, h, a, m, q in zip(cameras, hand, stub, masks, mm_px):
        m = (m[::step, ::step] > 0) & ~a
        inter = float(np.count_nonzero(h & m))
        union = float(np.count_nonzero(h | m))
        nm, nh = float(np.count_nonzero(m)), float(np.count_nonzero(h))
        out.append(ViewAgreement(c.name, inter / union if union else 0.0, 1.0 - inter / nm if nm else 1.0,
                                 1.0 - inter / nh if nh else 1.0, _unexplained_mm(m, h, a, float(q)) if depth else 0.0))
    return tuple(out)


#: A view whose IoU with the fitted model is this far below the median of the others'
#: disagrees with them (its mask, its calibration or its timing).
OUTLIER_IOU = 0.15


def deep_views(views, thresholds: QualityThresholds) -> list:
    """The views that leave a part of their masks deeper than
    ``thresholds.doubtful_unexplained_mm`` unexplained, where there are two of them or more
    (every view, with fewer): a finger left out or bent away; else ``[]``."""
    deep = [v for v in views if v.unexplained_mm > thresholds.doubtful_unexplained_mm]
    return deep if deep and len(deep) >= min(2, len(views)) else []


def assess(model: HandModel, pose, masks, cameras: Sequence[Camera], *, ok: bool = True,
           thresholds: QualityThresholds = QualityThresholds(), step: int = 2, forearm: bool = True,
           consistency=None, depth: bool = True) -> Quality:
    """The :class:`Quality` of a fit at ``pose`` (31,) of ``masks`` (N, H, W); ``ok``: the
    fitter's own verdict (False: NaN, so ``failed``); ``consistency``: the views' agreement
    before the fit (:func:`jaxhand.carve.view_consistency`): a disagreeing view there makes
    the frame doubtful at best. ``depth=False``: without the views' unexplained depth
    (:func:`view_agreement`), for callers that rank by the IoU only."""
    th = thresholds
    if not ok or not np.all(np.isfinite(np.asarray(pose))):
        return Quality("failed", (), 0.0, ("the fit ended in NaN",))
    views = view_agreement(model, pose, masks, cameras, step=step, forearm=forearm, depth=depth)
    before = tuple(consistency.disagreeing) if consistency is not None else ()
    after = tuple(v.camera for v in views if len(views) > 2 and v.iou < np.median(
        [u.iou for u in views if u is not v]) - OUTLIER_IOU)
    dis = before + tuple(c for c in after if c not in before)
    notes = [f"view {c!r} disagrees with the other views (before the fit)" for c in before]
    notes += [f"view {c!r} disagrees with the fitted model (IoU {next(v.iou for v in views if v.camera == c):.2f}, "
              "far below the other views')" for c in after if c not in before]
    mean = float(np.mean([v.iou for v in views]))
    failed = [f"view {v.camera!r}: IoU {v.iou:.2f} < {th.failed_iou:g}" for v in views if v.iou < th.failed_iou]
    failed += [f"view {v.camera!r}: {v.unexplained:.0%} of the mask unexplained" for v in views
               if v.unexplained > th.failed_unexplained]
    if failed:
        return Quality("failed", views, mean, tuple(failed + notes), dis)
    reasons = [f"mean IoU {mean:.2f} < {th.good_iou:g}"] if mean < th.good_iou else []
    reasons += [f"view {v.camera!r}: IoU {v.iou:.2f} < {th.doubtful_iou:g}" for v in views if v.iou < th.doubtful_iou]
    reasons += [f"view {v.camera!r}: {v.unexplained:.0%} of the mask unexplained" for v in views
                if v.unexplained > th.doubtful_unexplained]
    deep = deep_views(views, th)
    if deep:
        reasons.append("views " + ", ".join(repr(v.camera) for v in deep) + ": a part of the mask "
                       f"{max(v.unexplained_mm for v in deep):.0f} mm deep unexplained (a finger left out or "
                       "bent away?)")
    reasons += notes
    return Quality("doubtful" if reasons else "good", views, mean, tuple(reasons), dis)


def with_ambiguity(quality: Quality, tips, others, thresholds: QualityThresholds = QualityThresholds()) -> Quality:
    """``quality`` of a frame's chosen fit, with its fingertips ``tips`` (5, 3) mm, told how
    ambiguous the frame is: ``others`` are the frame's other fits as ``(mean IoU, fingertips
    (5, 3))``. ``ambiguity_mm`` is the largest mean fingertip distance to a fit whose mean
    IoU is within ``thresholds.ambiguous_iou`` of the chosen one's (0: none is). Above
    ``thresholds.doubtful_ambiguity_mm`` a ``good`` flag becomes ``doubtful``. Measured on
    the foreign-hand benchmark: the procedural fists' other fits come within 0.005 of the
    chosen IoU with fingertips 6-21 mm away, jaxhand's own renders' none (docs/foreign_hands.md)."""
    tips = np.asarray(tips, np.float64)
    near = [float(np.linalg.norm(np.asarray(t, np.float64) - tips, axis=-1).mean()) for iou, t in others
            if iou >= quality.iou_mean - thresholds.ambiguous_iou]
    amb = max(near, default=0.0)
    q = dataclasses.replace(quality, ambiguity_mm=amb)
    if amb > thresholds.doubtful_ambiguity_mm and q.flag == "good":
        q = dataclasses.replace(q, flag="doubtful", reasons=q.reasons + (
            f"ambiguous: another fit explains the silhouettes about as well (mean IoU within "
            f"{thresholds.ambiguous_iou:g}) with the fingertips {amb:.0f} mm away",))
    return q
