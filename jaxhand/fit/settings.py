"""Every settings class of the fitters, and the names they choose from.

What it holds: :class:`PaperSettings` (the literal method), :class:`LMSettings` (the
reformulation), :class:`FitSettings` (one frame end to end: method, octree level,
workspace, field level), :class:`TrackSettings` (sequences), :class:`ShapeSettings`
(per-user shape calibration), the method, objective and segment-mode names, and
:func:`needs_coverage`. These are frozen, hashable dataclasses (static arguments of the
jitted cores), with degrees and mm at this edge; configs build them with
:func:`jaxhand.config.build_settings`.

What it does not hold: the traced weights the residuals read (:mod:`jaxhand.fit.objective`
builds them from these settings) or anything that runs.
"""

from __future__ import annotations

import dataclasses

from ..camera import WORKSPACE_SIZE_MM
from ..errors import FitError
from ..field import MIN_NEAR

__all__ = ["METHODS", "OBJECTIVES", "FORCES", "SEGMENT_MODES", "SIDES", "MAX_CONTOUR_STRIDE", "needs_coverage",
           "PaperSettings", "LMSettings", "InitSettings", "QualityThresholds", "FitSettings", "TrackSettings",
           "ShapeSettings"]

#: The fitting methods, as named in settings, configs and the command line.
METHODS = ("paper", "lm")
#: ``LMSettings.objective``: the outside penalty alone, or with the other residual groups.
OBJECTIVES = ("paper", "full")
#: ``PaperSettings.force``: the attraction force's magnitude.
FORCES = ("distance", "unit")
#: ``FitSettings.side``: the hand's side, or ``auto`` (fit both, keep the better).
SIDES = ("right", "left", "auto")
#: ``ShapeSettings.segments``: how the bone-length factors are grouped.
SEGMENT_MODES = ("digit", "phalanx")


def needs_coverage(method: str, settings) -> bool:
    """Whether ``method`` with its ``settings`` (:class:`LMSettings` for ``lm``) uses the
    silhouette coverage data (:func:`jaxhand.fit.make_coverage`)."""
    return method == "lm" and settings.objective == "full" and settings.w_cover > 0


@dataclasses.dataclass(frozen=True)
class PaperSettings:
    """The literal method's settings (degrees and mm at this edge).

    ``step_deg``: the fixed joint step Δα; ``step_mm``: the wrist's translation step;
    ``max_iter``: the iteration cap; ``inside_threshold``: stop when this fraction of the
    vertices is inside (1.0 = the paper's ``Out = 0``); ``freeze_wrist``: keep the hand
    base fixed (the paper's simulator set-up); ``force``: ``"distance"`` (magnitude = outside
    distance, the matching force of the ½d² penalty) or ``"unit"`` (every outside vertex
    pulls with 1).
    """

    step_deg: float = 1.0
    step_mm: float = 1.0
    max_iter: int = 40
    inside_threshold: float = 1.0
    freeze_wrist: bool = True
    force: str = "distance"
    clip_limits: bool = True

    def __post_init__(self):
        if self.force not in FORCES:
            raise FitError(f"PaperSettings.force must be 'distance' or 'unit', got {self.force!r}")
        if self.max_iter < 1:
            raise FitError(f"PaperSettings.max_iter must be >= 1, got {self.max_iter}")


@dataclasses.dataclass(frozen=True)
class LMSettings:
    """The reformulation's settings.

    ``objective``: ``"paper"`` (the outside penalty alone) or ``"full"`` (plus the terms
    below); ``w_*`` are the weights of the residual groups (0 switches one off; the
    formulas are in :mod:`jaxhand.fit.objective`): ``w_out`` outside distance per vertex
    (mm), ``w_limit`` joint-limit violation (per degree), ``w_cover`` coverage: every
    silhouette contour sample should have a projected hand vertex near it (mm at the
    workspace, robustly capped at ``cover_cap_mm``), ``w_prior`` a weak pull toward the
    start pose (per degree), ``w_couple`` the DIP ≈ ⅔ PIP coupling (per degree),
    ``w_extend`` finger MP/PIP/DIP extension past straight (per degree; within the limits,
    but the silhouettes cannot tell a straight finger from a small MP-back/PIP-forward
    zig-zag). ``max_steps`` caps LM iterations (static); ``rtol``/``atol`` stop it.
    ``stall_steps`` > 0 (default 0: off) also ends a polish (the solve after the hypotheses'
    pick, or a single start's; ``converged``) once its cost fell by at most ``stall_rtol``
    (relative) over its last ``stall_steps`` steps: the polishes reach their plateau after
    10-15 of their 30 steps, and 5 halves a cold frame's kept iterations on jaxhand's own
    mesh at the same accuracy, but stops fists and foreign hands' located fits short
    (docs/speed.md, "Polishes that stop when they stall").
    ``starts``: the start hypotheses (objective ``full``), each a curl fraction (every
    digit's flexion DOFs moved that fraction of their upper limit) or a pair ``(proximal,
    distal)`` (finger MP and thumb CM/MP by the first, PIP/DIP and thumb IP by the
    second); all are solved in one batch for ``start_steps`` steps, each digit keeps the
    hypothesis that explains its own data best, and the combination is polished for
    ``max_steps``. One entry = a single start. ``refine``: a second round of the same kind
    around the polished pose (offsets, negative = open; the pose itself is kept as a
    hypothesis), ``refine_steps`` per hypothesis and ``refine_polish`` for the polish; ``()``
    switches it off.
    ``forearm``: the coverage term may explain contour samples by a forearm stub rigid
    with the wrist (:mod:`jaxhand.hand.forearm`), so a forearm in the silhouettes does not
    pull the palm or the thumb (harmless without one: no samples lie there).
    ``out_rows`` (objective ``full``): the outside group keeps the vertices with the
    largest outside distances only (0 = all ~2000): the Jacobian then needs the skinning
    Jacobian of those and of the assigned contour candidates only (2x faster steps, the
    same accuracy at 256; see docs/fitting.md). ``w_sil`` / ``sil_rows`` (objective
    ``full``): the 2-D silhouette group, the ``sil_rows`` largest distances (mm at the
    workspace) by which a hand vertex projects outside a mask over every view, weighted
    ``w_sil`` (``sil_rows`` 0 = off).
    """

    objective: str = "full"
    w_out: float = 1.0
    w_limit: float = 3.0
    w_cover: float = 0.3
    w_prior: float = 0.05
    w_couple: float = 0.3
    w_extend: float = 0.5
    starts: tuple = ((0.0, 0.0), (0.25, 0.25), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5), (0.25, 0.75), (0.75, 0.75))
    start_steps: int = 8
    cover_cap_mm: float = 12.0
    max_steps: int = 30
    rtol: float = 1e-4
    atol: float = 1e-4
    freeze_wrist: bool = True
    forearm: bool = True
    refine: tuple = ((0.15, 0.0), (-0.15, 0.0), (0.0, 0.15), (0.0, -0.15))
    refine_steps: int = 8
    refine_polish: int = 15
    out_rows: int = 256
    w_sil: float = 0.5
    sil_rows: int = 256
    stall_steps: int = 0
    stall_rtol: float = 1e-3

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise FitError(f"LMSettings.objective must be 'paper' or 'full', got {self.objective!r}")
        if self.max_steps < 1:
            raise FitError(f"LMSettings.max_steps must be >= 1, got {self.max_steps}")
        if not (isinstance(self.stall_steps, int) and self.stall_steps >= 0 and 0.0 <= float(self.stall_rtol) < 1.0):
            raise FitError(f"LMSettings: stall_steps must be an int >= 0 (0: off) and stall_rtol in [0, 1), got "
                           f"{self.stall_steps!r}, {self.stall_rtol!r}")
        for key in ("starts", "refine"):
            for c in getattr(self, key):
                pair = isinstance(c, tuple) and len(c) == 2 and all(isinstance(x, (int, float)) for x in c)
                if not (isinstance(c, (int, float)) or pair):
                    raise FitError(f"LMSettings.{key}: every entry is a curl fraction or a pair "
                                   f"(proximal, distal), got {c!r}")
        if not self.starts:
            raise FitError("LMSettings.starts must hold at least one start")
        if not (isinstance(self.out_rows, int) and self.out_rows >= 0):
            raise FitError(f"LMSettings.out_rows must be an int >= 0 (0 = every vertex), got {self.out_rows!r}")
        if not (isinstance(self.sil_rows, int) and self.sil_rows >= 0):
            raise FitError(f"LMSettings.sil_rows must be an int >= 0 (0 = no silhouette group), got {self.sil_rows!r}")


@dataclasses.dataclass(frozen=True)
class InitSettings:
    """The global initialisation of a frame whose hand base is unknown
    (:func:`jaxhand.fit.init.locate`). ``level``: the octree level it carves at (at most
    the fit's); ``turns``: start orientations per direction of the voxel model's long axis
    (turns about it: 4 covers both palm normals and both sides-on views); ``curls``: the
    fingers' curl in each orientation's starts (fractions of the flexion limits: open and
    half-closed, so a fist has a start near it); ``steps``: LM steps of each start's short
    solve (wrist free); ``keep``: the best starts (by silhouette IoU, over every side tried)
    that get the full fit, of which the best explaining fit is kept; ``restart``: a fit
    from these starts that is not flagged ``good`` is fitted again from a flat hand at its
    own fitted wrist and, ``restart_shift_mm`` > 0, at that wrist moved by that much along
    the hand's radial and distal axes (5 more fits; 0: the one), and the fit that explains
    the silhouettes best is kept (a palm a few mm off can put a finger in its neighbour's
    place: docs/foreign_hands.md); ``recheck``: a located fit that is ``good`` is fitted
    once more from a flat hand at its own wrist, and the better of the two kept (a good
    IoU can hide one finger curled where the masks show it straight); ``curl``: a located
    fit still ``doubtful`` after its restarts is fitted again with each straight finger
    curled in turn (:func:`jaxhand.fit.init.curled_starts`; a curled finger can be fitted
    straight, laid beside its neighbour), and the better kept (not a ``failed`` one, whose
    hand is wrong as a whole)."""

    level: int = 6
    turns: int = 4
    curls: tuple = (0.0, 0.5)
    steps: int = 15
    keep: int = 3
    restart: bool = True
    restart_shift_mm: float = 18.0
    recheck: bool = True
    curl: bool = True

    def __post_init__(self):
        for name in ("recheck", "curl"):
            if not isinstance(getattr(self, name), bool):
                raise FitError(f"InitSettings: {name} must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.restart, bool) or not (0.0 <= float(self.restart_shift_mm) <= 100.0):
            raise FitError(f"InitSettings: restart must be true or false and restart_shift_mm in [0, 100] mm, "
                           f"got {self.restart!r}, {self.restart_shift_mm!r}")
        if not (1 <= self.level <= 9) or self.turns < 1 or self.steps < 1 or self.keep < 1 or not self.curls:
            raise FitError(f"InitSettings: level must be in 1..9, turns, steps and keep >= 1 and curls not "
                           f"empty, got {self}")


@dataclasses.dataclass(frozen=True)
class QualityThresholds:
    """The thresholds of a fit's quality flag (fractions, and one depth in mm;
    :mod:`jaxhand.fit.quality`): ``failed`` when the fit ended in NaN, some view's
    silhouette IoU is below ``failed_iou`` or some view leaves more than
    ``failed_unexplained`` of its mask unexplained; ``doubtful`` when the mean IoU is below
    ``good_iou``, some view's is below ``doubtful_iou`` or some view leaves more than
    ``doubtful_unexplained`` of its mask unexplained, or two views (every view, with
    fewer) leave a part of their masks deeper than ``doubtful_unexplained_mm`` (mm at the
    hand) unexplained, or another fit of the frame whose mean IoU is within
    ``ambiguous_iou`` of the chosen one's puts the fingertips more than
    ``doubtful_ambiguity_mm`` (mean, mm) away; ``good`` otherwise. Measured on the
    foreign-hand benchmark (docs/foreign_hands.md)."""

    good_iou: float = 0.88
    doubtful_iou: float = 0.75
    failed_iou: float = 0.60
    doubtful_unexplained: float = 0.20
    failed_unexplained: float = 0.30
    doubtful_unexplained_mm: float = 22.0
    ambiguous_iou: float = 0.005
    doubtful_ambiguity_mm: float = 5.0

    def __post_init__(self):
        if not (0 <= self.failed_iou <= self.doubtful_iou <= self.good_iou <= 1) or not (
                0 <= self.doubtful_unexplained <= self.failed_unexplained <= 1):
            raise FitError(f"QualityThresholds: need 0 <= failed_iou <= doubtful_iou <= good_iou <= 1 and "
                           f"0 <= doubtful_unexplained <= failed_unexplained <= 1, got {self}")
        if not (self.ambiguous_iou >= 0 and self.doubtful_ambiguity_mm > 0):
            raise FitError("QualityThresholds: need ambiguous_iou >= 0 and doubtful_ambiguity_mm > 0 mm, "
                           f"got {self.ambiguous_iou}, {self.doubtful_ambiguity_mm}")
        if not self.doubtful_unexplained_mm > 0:
            raise FitError("QualityThresholds: doubtful_unexplained_mm must be > 0 mm, "
                           f"got {self.doubtful_unexplained_mm}")


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """Everything a frame's fit needs besides the data. ``method``: ``paper`` or ``lm``;
    ``level``: the octree's finest level; ``center``/``size``: the workspace cube (mm);
    ``field_level``: the distance field's level (``None``: :func:`jaxhand.field.build_field`'s
    default, the octree's level up to 8, i.e. 2 mm cells for the 512 mm cube; a coarser
    field is faster to build, see docs/fitting.md); ``field_near``: the cells a side of the
    field's full-resolution grid, at most (:func:`jaxhand.field.build_field`'s ``near``;
    ``None``: its default, 128 of level 8's 192 cells, the rest at 4 mm; 192 keeps level 8
    on one grid, at ~4x the build time; docs/fitting.md); ``side``: the hand's side, ``"right"``,
    ``"left"``, ``"auto"`` (fit both and keep the one whose silhouettes agree better with
    the masks) or ``None`` (the model's own side: right for the default hand);
    ``check_views``: test the views' agreement before the fit
    (:func:`jaxhand.carve.view_consistency`; a disagreeing view makes the frame doubtful at
    best); ``drop_views``: camera names left out of the fit; ``drop_disagreeing``: leave out
    the views the check finds disagreeing too; ``paper``/``lm``: the methods' own settings; ``init``: the global
    initialisation of a frame without a start pose (:class:`InitSettings`); ``quality``:
    the thresholds of the result's quality flag (:class:`QualityThresholds`)."""

    method: str = "lm"
    level: int = 7
    center: tuple = (0.0, 0.0, 0.0)
    size: float = WORKSPACE_SIZE_MM
    field_level: int | None = None
    field_near: int | None = None
    side: str | None = None
    check_views: bool = True
    drop_views: tuple = ()
    drop_disagreeing: bool = False
    paper: PaperSettings = PaperSettings()
    lm: LMSettings = LMSettings()
    init: InitSettings = InitSettings()
    quality: QualityThresholds = QualityThresholds()

    def __post_init__(self):
        if self.method not in METHODS:
            raise FitError(f"unknown method {self.method!r}; expected one of {METHODS}")
        if not isinstance(self.drop_views, tuple) or not all(isinstance(v, str) for v in self.drop_views):
            raise FitError(f"drop_views must be a tuple of camera names, got {self.drop_views!r}")
        if self.side is not None and self.side not in SIDES:
            raise FitError(f"side must be one of {SIDES} (or None: the model's own), got {self.side!r}")
        if not (1 <= int(self.level) <= 9):
            raise FitError(f"level must be in 1..9, got {self.level}")
        if self.field_level is not None and not (1 <= int(self.field_level) <= int(self.level)):
            raise FitError(f"field_level must be in 1..level ({self.level}), got {self.field_level}")
        if self.field_near is not None and (isinstance(self.field_near, bool) or not isinstance(self.field_near, int)
                                            or self.field_near < MIN_NEAR):
            raise FitError(f"field_near must be None or a number of cells >= {MIN_NEAR}, got {self.field_near!r}")


#: The largest ``TrackSettings.contour_stride`` (every 8th of the ``N_CONTOUR`` samples).
MAX_CONTOUR_STRIDE = 8


@dataclasses.dataclass(frozen=True)
class TrackSettings:
    """Settings of :func:`jaxhand.fit.track.track`. ``smooth``: weight of the temporal term
    (per degree of change from the previous frame, scaled like the LM start prior, which
    it replaces); ``curl``: the per-digit hypotheses move every flexion DOF ``±curl`` of its
    upper limit (0: a single start); ``hyp_steps``: LM steps of each hypothesis; ``steps``:
    LM steps of the polish; ``lost_inside``: a frame whose inside rate falls below this is
    lost; ``lost_cost``: or whose final cost exceeds this multiple of the running median
    (over the last 20 tracked frames, once 3 are known); ``lost_jump_deg``: or whose largest
    finger joint change exceeds this; ``free_wrist``: fit the wrist too (on by default: a
    tracked hand moves); ``prefetch``: frames carved ahead in a background thread (0: none);
    ``calibrate_frames``: calibrate the hand's shape (:func:`jaxhand.fit.shape.calibrate_shape`)
    on the first this many tracked frames whose fit is an open hand, then go on with that
    profile (0: off); ``open_deg``: a fit is an open hand when none of the fingers' flexions
    (MP, PIP, DIP) exceeds this (degrees); ``contour_stride``: a warm-started frame's
    coverage term uses every this-many-th contour sample of each view (1: all
    ``N_CONTOUR``; a re-initialisation always uses all)."""

    smooth: float = 0.1
    curl: float = 0.12
    hyp_steps: int = 2
    steps: int = 2
    lost_inside: float = 0.9
    lost_cost: float = 4.0
    lost_jump_deg: float = 45.0
    free_wrist: bool = True
    prefetch: int = 1
    calibrate_frames: int = 0
    open_deg: float = 20.0
    contour_stride: int = 1

    def __post_init__(self):
        if self.calibrate_frames < 0 or self.open_deg <= 0:
            raise FitError(f"TrackSettings: calibrate_frames must be >= 0 and open_deg > 0, got "
                           f"{self.calibrate_frames}, {self.open_deg}")
        if not (isinstance(self.contour_stride, int) and 1 <= self.contour_stride <= MAX_CONTOUR_STRIDE):
            raise FitError(f"TrackSettings: contour_stride must be an int in 1..{MAX_CONTOUR_STRIDE}, got "
                           f"{self.contour_stride!r}")
        if self.steps < 1 or self.hyp_steps < 1:
            raise FitError(f"TrackSettings: steps and hyp_steps must be >= 1, got {self.steps}, {self.hyp_steps}")
        if not (0.0 <= self.curl < 1.0):
            raise FitError(f"TrackSettings.curl must be in [0, 1), got {self.curl}")
        if self.prefetch < 0:
            raise FitError(f"TrackSettings.prefetch must be >= 0, got {self.prefetch}")


@dataclasses.dataclass(frozen=True)
class ShapeSettings:
    """Settings of :func:`jaxhand.fit.shape.calibrate_shape` (mm and degrees at this edge).

    ``segments``: ``"digit"`` or ``"phalanx"`` (see :mod:`jaxhand.fit.shape`);
    ``fit_width``: estimate the palm-width factor; ``rounds``: joint solves (between two, a
    multi-start pose fit on the current shape); ``steps``: LM steps per joint solve
    (static); ``n_contour``: contour samples per view; ``w_sil``, ``w_cover`` (per mm),
    ``cover_cap_mm``: the silhouette and coverage terms; ``w_limit``, ``w_prior``,
    ``w_couple`` (per degree): the pose terms of the ``lm`` fitter, with
    :class:`LMSettings`' defaults; ``w_shape``: the length factors' prior (per percent away
    from the scale); ``free_wrist``: fit the wrist's 6 DOF (default; off when the hand base
    is known); ``fit_knuckles``: estimate each finger's knuckle (MP) offset in the palm
    plane, ``fit_thumb``: the thumb base's offset and axes; ``w_palm``: the prior of the
    palm's width and its metacarpals' length factors (per percent away from the scale: the
    wrist end of a silhouette is a cut, not the palm's outline); the offsets' priors toward the
    template: ``w_knuckle_x`` (distal; an open hand does not show it), ``w_knuckle_y``,
    ``w_thumb_base`` (per mm), ``w_thumb_axes`` (per degree); ``refit``: start each frame's
    pose from the multi-start pose fit (:func:`~jaxhand.fit.api.fit_frame`, the template)
    of its start pose.
    """

    segments: str = "digit"
    fit_width: bool = True
    fit_knuckles: bool = True
    fit_thumb: bool = True
    refit: bool = True
    w_palm: float = 0.05
    w_knuckle_x: float = 1.0
    w_knuckle_y: float = 0.5
    w_thumb_base: float = 1.0
    w_thumb_axes: float = 0.3
    rounds: int = 1
    steps: int = 40
    n_contour: int = 256
    w_sil: float = 1.0
    w_cover: float = 0.5
    cover_cap_mm: float = 12.0
    w_limit: float = LMSettings.w_limit
    w_prior: float = LMSettings.w_prior
    w_couple: float = LMSettings.w_couple
    w_shape: float = 0.05
    free_wrist: bool = True
    rtol: float = 1e-5
    atol: float = 1e-5

    def __post_init__(self):
        if self.segments not in SEGMENT_MODES:
            raise FitError(f"ShapeSettings.segments must be one of {SEGMENT_MODES}, got {self.segments!r}")
        if self.rounds < 1 or self.steps < 1 or self.n_contour < 8:
            raise FitError(f"ShapeSettings: rounds and steps must be >= 1 and n_contour >= 8, got "
                           f"{self.rounds}, {self.steps}, {self.n_contour}")
