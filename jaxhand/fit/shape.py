"""Per-user hand shape: estimate a :class:`~jaxhand.hand.profile.HandProfile` (global
scale, palm width, bone lengths) jointly with the poses of a few frames.

The paper's modelling error is the gap between the model's hand and the user's. Here the
shape parameters (:class:`~jaxhand.hand.profile.ShapeParams`: log factors) and the
frames' poses are one nonlinear least-squares problem, solved by ``optimistix``
Levenberg-Marquardt through the differentiable template deformation
:func:`~jaxhand.hand.profile.reshape` and the one skinning function. Per frame the
residuals are measured on the silhouettes themselves (pixel-exact, finer than any
voxel):

* silhouette: for every surface vertex and view, how far (mm at the workspace) its
  projection falls outside the mask (beyond a one-pixel slack): a hand's every point
  projects inside every silhouette, so the model may not be larger than the hand;
* coverage: for ``n_contour`` samples of each mask's outline, the offset (mm, robustly
  capped) of the nearest projected vertex across the outline, and a quarter of its offset
  along it (vertices are mm apart along a finger): the silhouette must be explained, so
  the model may not be smaller either;
* the pose terms of the ``lm`` fitter: joint limits, a weak pull toward the start pose,
  the DIP-PIP coupling;

and once: a weak prior on the length factors relative to the scale (per percent), which
settles what the views leave open. The length parameters are grouped
(``ShapeSettings.segments``): ``"digit"`` -- one factor for the four metacarpals and one
per digit, what an open hand determines (its straight fingers show their lengths, not
where their joints are); ``"phalanx"`` -- one per bone, for captures with bent fingers.

``rounds`` > 1 alternates the joint solve with the ordinary multi-start pose fit
(:func:`~jaxhand.fit.api.fit_frame`) on the current shape, which re-seeds the poses of
frames with bent fingers.

What it holds: :func:`calibrate_shape`, :class:`ShapeResult`, :func:`shape_groups`,
:func:`describe`, the per-frame silhouette data and the joint residuals. The settings
(:class:`ShapeSettings`, ``SEGMENT_MODES``) are in :mod:`jaxhand.fit.settings` (re-exported
here); the pose terms' formulas are :mod:`jaxhand.fit.objective`' and the contour sampling
:mod:`jaxhand.fit.coverage`'s; the profile files and the template deformation are
:mod:`jaxhand.hand.profile`'s.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Sequence

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..camera import Camera, project
from ..errors import FitError
from ..hand import FINGERS, N_DOF, HandModel, default_hand, skin
from ..hand.profile import LENGTH_BONES, N_LENGTH, THUMB_AXES, HandProfile, ShapeParams, hand_dims, reshape
from ..parallel import thread_map
from ..program_cache import cached_jit
from .api import fit_frame, hands_for
from .init import locate
from .coverage import contour_samples, mm_per_px, outside_distance_image, stack_cameras
from .pose import check_pose, free_dofs
from .quality import assess
from .objective import coupling_term, limit_term, prior_term
from .settings import SEGMENT_MODES, FitSettings, ShapeSettings

__all__ = ["ShapeSettings", "ShapeResult", "calibrate_shape", "calibrate_from_starts", "unknown_base_starts",
           "shape_groups", "describe", "SEGMENT_MODES"]

#: Every ``_STRIDE``-th vertex is a candidate nearest vertex of a contour sample.
_STRIDE = 1
#: Weight of a contour sample's offset along the contour relative to across it: vertices
#: are a few mm apart along a finger, so only the offset across the outline is a misfit.
_TANGENTIAL = 0.25
#: Pixels (from a hand pixel centre) a projected vertex may lie outside its mask for free.
_SIL_SLACK = 1.0
#: The length factors' prior is per percent.
_PERCENT = 100.0
#: After the scale, palm width and length groups, the parameter vector holds the knuckle
#: offsets (4 x 2, mm), the thumb base's (3, mm) and the thumb's base axes (3, rad).
_N_OFFSETS = 8 + 3 + 3


def shape_groups(segments: str) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """The length-parameter groups: ``(name, bones)`` pairs; a group's factor multiplies
    every bone in it."""
    if segments == "digit":
        return ((("metacarpals", tuple(f"{f}_meta" for f in FINGERS)),
                 ("thumb", ("thumb_meta", "thumb_prox", "thumb_dist")))
                + tuple((f, (f"{f}_prox", f"{f}_mid", f"{f}_dist")) for f in FINGERS))
    if segments == "phalanx":
        return tuple((n, (n,)) for n in LENGTH_BONES)
    raise FitError(f"unknown segments mode {segments!r}; expected one of {SEGMENT_MODES}")


def _group_matrix(segments: str) -> np.ndarray:
    """(19, G) 0/1: bone k belongs to group g."""
    groups = shape_groups(segments)
    G = np.zeros((N_LENGTH, len(groups)), np.float32)
    for g, (_, bones) in enumerate(groups):
        for b in bones:
            G[LENGTH_BONES.index(b), g] = 1.0
    return G


@dataclasses.dataclass(frozen=True)
class ShapeResult:
    """What :func:`calibrate_shape` found: ``profile`` (write it with
    :func:`~jaxhand.hand.profile.save_profile`), ``model`` (its :class:`HandModel`),
    ``poses`` (F, 31) per frame, ``dims`` (:func:`~jaxhand.hand.profile.hand_dims` of the
    model), ``cost`` per joint solve (start, end), ``steps`` LM steps taken per joint
    solve, ``inside`` the fraction of projected vertices inside every mask per frame,
    ``time_s`` wall time."""

    profile: HandProfile
    model: HandModel
    poses: np.ndarray
    dims: dict
    cost: list
    steps: list
    inside: np.ndarray
    time_s: float


# --------------------------------------------------------------------------- frame data


class _Frames(eqx.Module):
    """Stacked silhouette data of F frames seen by N cameras."""

    K: jnp.ndarray  # (N, 3, 3)
    dist: jnp.ndarray  # (N, 5)
    R: jnp.ndarray  # (N, 3, 3)
    t: jnp.ndarray  # (N, 3)
    dt: jnp.ndarray  # (F, N, H, W) px outside each mask (0 inside)
    contour: jnp.ndarray  # (F, N, n_contour, 2) px
    normal: jnp.ndarray  # (F, N, n_contour, 2) the outline's outward unit normal there
    mm_per_px: jnp.ndarray  # (N,)


def _contour_normals(mask, pts) -> np.ndarray:
    """Outward unit normals (P, 2) of a mask's outline at ``pts`` (P, 2) px: the
    gradient of its smoothed signed distance."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    sd = (cv2.distanceTransform(1 - m, cv2.DIST_L2, 5) - cv2.distanceTransform(m, cv2.DIST_L2, 5))
    sd = cv2.GaussianBlur(sd.astype(np.float32), (0, 0), 1.5)
    gy, gx = np.gradient(sd)
    x = np.clip(np.round(pts[:, 0]).astype(int), 0, m.shape[1] - 1)
    y = np.clip(np.round(pts[:, 1]).astype(int), 0, m.shape[0] - 1)
    n = np.stack([gx[y, x], gy[y, x]], -1)
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)).astype(np.float32)


def _frames_data(masks_list, cameras, n_contour, center) -> _Frames:
    dts, cts, nts = [], [], []
    for f, masks in enumerate(masks_list):
        masks = np.asarray(masks)
        if masks.ndim != 3 or masks.shape[0] != len(cameras):
            raise FitError(f"calibrate_shape: frame {f}: masks must be (N, H, W) with N = {len(cameras)} "
                           f"cameras, got shape {masks.shape}")
        for n, (m, cam) in enumerate(zip(masks, cameras)):
            if not np.any(m):
                raise FitError(f"calibrate_shape: frame {f}, camera {getattr(cam, 'name', n)!r}: the mask is empty")
        dts.append(np.stack([outside_distance_image(m, _SIL_SLACK) for m in masks]))
        pts = np.stack([contour_samples(m, n_contour) for m in masks])
        nrm = np.stack([_contour_normals(m, c) for m, c in zip(masks, pts)])
        # Contour pixels are hand pixels: the outline runs half a pixel further out.
        cts.append(pts + 0.5 * nrm)
        nts.append(nrm)
    if len({d.shape for d in dts}) != 1:
        raise FitError("calibrate_shape: every frame's masks must have the same size")
    return _Frames(*stack_cameras(cameras), jnp.asarray(np.stack(dts)), jnp.asarray(np.stack(cts)),
                   jnp.asarray(np.stack(nts)), mm_per_px(cameras, center))


def _bilinear(img, uv):
    """Sample ``img`` (H, W) at ``uv`` (P, 2) px (x, y), clamped to the image."""
    H, W = img.shape
    x = jnp.clip(uv[:, 0], 0.0, W - 1.0)
    y = jnp.clip(uv[:, 1], 0.0, H - 1.0)
    x0 = jnp.clip(jnp.floor(x), 0, W - 2).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(y), 0, H - 2).astype(jnp.int32)
    fx, fy = x - x0, y - y0
    a = img[y0, x0]
    b = img[y0, x0 + 1]
    c = img[y0 + 1, x0]
    d = img[y0 + 1, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


# --------------------------------------------------------------------------- residuals


class ShapeWeights(eqx.Module):
    """The joint solve's weights (traced): ``sil``, ``cover`` (per mm), the pose terms'
    ``limit``, ``prior``, ``couple`` (per degree, as :class:`~jaxhand.fit.objective.Weights`'),
    ``shape`` (1 + G,) the palm width's and each length group's prior (per percent),
    ``knuckle`` (2,) along x and y, ``thumb_base`` (per mm),
    ``thumb_axes`` (per degree) and ``cap`` the coverage cap (mm)."""

    sil: jnp.ndarray
    cover: jnp.ndarray
    limit: jnp.ndarray
    prior: jnp.ndarray
    couple: jnp.ndarray
    shape: jnp.ndarray
    knuckle: jnp.ndarray
    thumb_base: jnp.ndarray
    thumb_axes: jnp.ndarray
    cap: jnp.ndarray

    @classmethod
    def of(cls, s: ShapeSettings) -> "ShapeWeights":
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        # The palm's own factors (its width, the metacarpals' lengths) have the palm's
        # prior, every other length group the lengths' (per percent).
        palm = [any(b.endswith("_meta") and b != "thumb_meta" for b in bones) for _, bones in shape_groups(s.segments)]
        shape = [s.w_palm] + [s.w_palm if p else s.w_shape for p in palm]
        return cls(f(s.w_sil), f(s.w_cover), f(s.w_limit), f(s.w_prior), f(s.w_couple), f(shape),
                   f((s.w_knuckle_x, s.w_knuckle_y)), f(s.w_thumb_base), f(s.w_thumb_axes), f(s.cover_cap_mm))


class _Args(eqx.Module):
    template: HandModel
    data: _Frames
    base: jnp.ndarray  # (F, 31) poses the free DOFs are written into
    prior: jnp.ndarray  # (F, 31) start poses of the pose prior
    G: jnp.ndarray  # (19, G) length groups
    mask: jnp.ndarray  # (2 + G + 14,) 1 for the shape parameters this stage solves for
    w: ShapeWeights


def _params_from(th, G) -> ShapeParams:
    """The :class:`ShapeParams` of a parameter vector ``th`` (2 + G + 14,) with length
    groups ``G`` (19, G)."""
    g = G.shape[1]
    k = 2 + g
    return ShapeParams(th[0], th[1], G @ th[2:k], th[k:k + 8].reshape(4, 2), th[k + 8:k + 11], th[k + 11:k + 14])


def _params_of(theta, args: _Args) -> ShapeParams:
    return _params_from(theta * args.mask, args.G)


def _shape_prior(theta, args: _Args):
    """The weak priors toward the template: the length groups per percent, the knuckle
    and thumb-base offsets per mm, the thumb's axes per degree."""
    w, k = args.w, 2 + args.G.shape[1]
    return jnp.concatenate([w.shape * _PERCENT * theta[1:k], (w.knuckle * theta[k:k + 8].reshape(4, 2)).reshape(-1),
                            w.thumb_base * theta[k + 8:k + 11], w.thumb_axes * jnp.degrees(theta[k + 11:k + 14])])


def _frame_residuals(model, pose, start, dt, contour, normal, args: _Args):
    d = args.data
    w = args.w
    v = skin(model, pose)

    def view(K, dist, R, t, img, pts, nrm, s):
        uv, _ = project(Camera(K, dist, R, t), v)
        r_sil = _bilinear(img, uv) * s
        cand = jax.lax.stop_gradient(uv[::_STRIDE])
        pq = pts @ cand.T
        d2 = jnp.sum(cand * cand, -1)[None, :] - 2.0 * pq
        j = jnp.argmin(d2, axis=-1) * _STRIDE
        e = (uv[j] - pts) * s
        across = jnp.sum(e * nrm, -1)
        along = nrm[:, 0] * e[:, 1] - nrm[:, 1] * e[:, 0]
        cap = w.cap
        return r_sil, jnp.concatenate([cap * jnp.tanh(across / cap), _TANGENTIAL * cap * jnp.tanh(along / cap)])

    r_sil, r_cov = jax.vmap(view)(d.K, d.dist, d.R, d.t, dt, contour, normal, d.mm_per_px)
    return jnp.concatenate([w.sil * r_sil.reshape(-1), w.cover * r_cov.reshape(-1), limit_term(model, pose, w).r,
                            prior_term(model, pose, start, w).r, coupling_term(pose, w).r])


def _residuals(y, args: _Args, *, free):
    X, theta = y
    model = reshape(args.template, _params_of(theta, args))
    poses = args.base.at[:, jnp.asarray(free)].set(X)
    r = jax.vmap(lambda p, s, dt, c, n: _frame_residuals(model, p, s, dt, c, n, args))(
        poses, args.prior, args.data.dt, args.data.contour, args.data.normal)
    return jnp.concatenate([r.reshape(-1), _shape_prior(theta, args)])


@cached_jit(static_argnames=("free", "steps", "rtol", "atol"))
def _joint_core(template, data, poses0, prior, theta0, G, mask, w, *, free, steps, rtol, atol):
    args = _Args(template, data, poses0, prior, G, mask, w)
    fn = functools.partial(_residuals, free=free)
    y0 = (poses0[:, jnp.asarray(free)], theta0)
    import lineax as lx  # here, not at the top: see jaxhand.fit.lm.solve
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(fn, solver, y0, args, max_steps=steps, throw=False)
    X, theta = sol.value
    c0 = 0.5 * jnp.sum(fn(y0, args) ** 2)
    c1 = 0.5 * jnp.sum(fn(sol.value, args) ** 2)
    poses = poses0.at[:, jnp.asarray(free)].set(X)
    model = reshape(template, _params_of(theta, args))
    inside = jax.vmap(lambda p, dt: _inside_all(model, p, dt, data))(poses, data.dt)
    return poses, theta, c0, c1, sol.stats["num_steps"], inside


def _inside_all(model, pose, dt, data: _Frames):
    v = skin(model, pose)

    def view(K, dist, R, t, img):
        uv, _ = project(Camera(K, dist, R, t), v)
        return _bilinear(img, uv) <= 0.5

    return jnp.mean(jnp.all(jax.vmap(view)(data.K, data.dist, data.R, data.t, dt), axis=0).astype(jnp.float32))


# --------------------------------------------------------------------------- the API


def calibrate_shape(masks_list: Sequence, cameras: Sequence[Camera], init_poses, *,
                    settings: ShapeSettings = ShapeSettings(), side: str = "right",
                    fit_settings=None, center=(0.0, 0.0, 0.0), notes: dict | None = None) -> ShapeResult:
    """Estimate the hand's shape and the poses of F frames.

    ``masks_list``: F frames, each (N, H, W) masks of the N ``cameras``; ``init_poses``
    (F, 31) or (31,) start poses (radians/mm; e.g. from :func:`~jaxhand.fit.init.init_from_voxels`
    or a known base); ``side``: the hand's side (the shape is relative to that side's
    default hand, the template); ``fit_settings``: the
    :class:`~jaxhand.fit.api.FitSettings` of the pose fits between joint solves
    (``rounds`` > 1); ``center``: the workspace centre (for mm per pixel); ``notes``: put
    in the profile's ``calibration`` record. Frames of an open hand (fingers straight,
    some spread) fix the scale, palm and digit lengths; bent fingers fix the phalanges.
    """
    t_start = time.perf_counter()
    if side not in ("right", "left"):
        raise FitError(f"calibrate_shape: side must be 'right' or 'left', got {side!r}")
    template = default_hand(side)
    if len(masks_list) < 1:
        raise FitError("calibrate_shape: needs at least one frame")
    P = np.asarray(init_poses, np.float64)
    if P.ndim == 1:
        P = np.repeat(P[None], len(masks_list), 0)
    if P.shape != (len(masks_list), N_DOF):
        raise FitError(f"calibrate_shape: init_poses must be (31,) or ({len(masks_list)}, 31), got {P.shape}")
    P = np.stack([np.asarray(check_pose(p, f"init_poses[{i}]")) for i, p in enumerate(P)])
    s = settings
    data = _frames_data(masks_list, cameras, s.n_contour, center)
    G = jnp.asarray(_group_matrix(s.segments))
    w = ShapeWeights.of(s)
    free = free_dofs(not s.free_wrist)
    stages = _stage_masks(s, G.shape[1])
    theta = jnp.zeros(len(stages[0]), jnp.float32)
    poses = jnp.asarray(P, jnp.float32)
    costs, steps, inside = [], [], None
    for r, mk in enumerate(stages):
        if r > 2 or (r == 2 and s.refit):
            # On the scaled shape, the multi-start pose fit from the given start (the first
            # joint solve) or from the last solve's pose (later rounds).
            poses = _refit_poses(masks_list, cameras, jnp.asarray(P, jnp.float32) if r == 2 else poses,
                                 _params_from(theta * jnp.asarray(mk), G), template, fit_settings, s.free_wrist)
        poses, theta, c0, c1, n, inside = _joint_core(template, data, poses, poses, theta, G, jnp.asarray(mk), w,
                                                      free=free, steps=s.steps, rtol=s.rtol, atol=s.atol)
        costs.append((float(c0), float(c1)))
        steps.append(int(n))
    theta = theta * jnp.asarray(stages[-1])
    if not np.all(np.isfinite(np.asarray(theta))) or not np.all(np.isfinite(np.asarray(poses))):
        raise FitError("calibrate_shape: the joint solve produced NaN (check the masks and the start poses)")
    rec = {"frames": len(masks_list), "views": len(cameras), "segments": s.segments,
           "rounds": s.rounds, "knuckles": s.fit_knuckles, "thumb": s.fit_thumb, "cost": [list(c) for c in costs],
           "inside_rate": [round(float(x), 5) for x in np.asarray(inside)]}
    if notes:
        rec.update(notes)
    try:
        profile = HandProfile.from_params(_params_from(theta, G), side=template.side, calibration=rec)
    except Exception as e:  # an estimate outside the plausible range
        raise FitError(f"calibrate_shape: the estimated shape is not plausible ({e}); "
                       "check that the frames show an open hand and the start poses") from None
    model = profile.model()
    return ShapeResult(profile=profile, model=model, poses=np.asarray(poses), dims=hand_dims(model),
                       cost=costs, steps=steps, inside=np.asarray(inside),
                       time_s=time.perf_counter() - t_start)


def _stage_masks(s: ShapeSettings, n_groups: int) -> list[np.ndarray]:
    """The parameters each joint solve frees (one compiled solve: the mask is traced): the
    poses alone on the template, then the scale and palm width with them, then every
    length group and the knuckle and thumb offsets too; each later round first re-fits the
    poses (multi-start) on the current shape."""
    width = 1.0 if s.fit_width else 0.0
    offsets = np.r_[np.full(8, float(s.fit_knuckles)), np.full(6, float(s.fit_thumb))]
    k = 2 + n_groups + _N_OFFSETS
    full = np.r_[1.0, width, np.ones(n_groups), offsets].astype(np.float32)
    return [np.zeros(k, np.float32), np.r_[1.0, width, np.zeros(k - 2)].astype(np.float32)] + [full] * s.rounds


def unknown_base_starts(masks_list: Sequence, cameras: Sequence[Camera], fit_settings: FitSettings,
                        model: HandModel | None = None) -> list:
    """The start sets of :func:`calibrate_from_starts` for frames whose hand base is
    unknown, each ``(side, poses (F, 31))``: the frames' fits with ``model`` (default: the
    default hand; :func:`jaxhand.fit.fit_frame`: located, restarted where not good) and
    their located starts (:func:`jaxhand.fit.init.locate`, once a frame: the fit starts
    from the same candidates). The side of a set is its last frame's."""
    hands = hands_for(fit_settings, model)
    # The frames side by side on the CPU's threads (jaxhand.parallel: the same results).
    located = thread_map(lambda m: locate(m, cameras, fit_settings, hands), masks_list)
    fits = thread_map(lambda mc: fit_frame(mc[0], cameras, None, fit_settings, model=model, located=mc[1])[0],
                      list(zip(masks_list, located)))
    found = [c[0] for c in located]
    return [(fits[-1].side, np.stack([np.asarray(r.pose) for r in fits])),
            (found[-1].model.side, np.stack([np.asarray(c.pose) for c in found]))]


def calibrate_from_starts(masks_list: Sequence, cameras: Sequence[Camera], candidates, **kw) -> ShapeResult:
    """:func:`calibrate_shape` from each of several start sets ``candidates`` (``[(side,
    init_poses (F, 31)), ...]``, e.g. the frames' fits and their located starts; a set
    equal to an earlier one is skipped), keeping the result whose fitted poses explain the
    masks best (mean silhouette IoU over the frames, :func:`jaxhand.fit.quality.assess`).
    A start that holds a finger in its neighbour's place bends the shape to it, and which
    start does so differs from hand to hand (docs/foreign_hands.md). ``kw``: passed to
    :func:`calibrate_shape` (not ``side``). A start set whose calibration fails is passed
    over; when every one fails, the last error is raised."""
    seen = []
    for side, P in candidates:
        P = np.asarray(P, np.float64)
        if not any(side == s0 and P.shape == p0.shape and np.allclose(P, p0) for s0, p0 in seen):
            seen.append((side, P))

    def calibrated(item):
        side, P = item
        try:
            res = calibrate_shape(masks_list, cameras, P, side=side, **kw)
        except FitError as e:
            return None, e, -1.0
        score = float(np.mean([assess(res.model, p, m, cameras, depth=False).iou_mean
                               for p, m in zip(res.poses, masks_list)]))
        return res, None, score

    # The start sets side by side on the CPU's threads; the best chosen in their order.
    best, best_score, error = None, -1.0, None
    for res, e, score in thread_map(calibrated, seen):
        if res is None:
            error = e
        elif score > best_score:
            best, best_score = res, score
    if best is None:
        raise error if error is not None else FitError("calibrate_from_starts: no start set given")
    return best


def _refit_poses(masks_list, cameras, poses, params: ShapeParams, template, fit_settings, free_wrist):
    """Multi-start pose fits (``fit_frame``) of every frame on the shape ``params``, from
    its current pose, on ``template``'s side (the wrist free when ``free_wrist``)."""
    fs = fit_settings or FitSettings()
    fs = dataclasses.replace(fs, lm=dataclasses.replace(fs.lm, freeze_wrist=not free_wrist))
    if hasattr(fs, "side"):
        fs = dataclasses.replace(fs, side=template.side)
    model = reshape(template, params)

    def refit(mp):
        res, _ = fit_frame(mp[0], cameras, mp[1], fs, model=model)
        return res.pose if res.ok else mp[1]

    out = thread_map(refit, list(zip(masks_list, poses)))  # the frames side by side
    return jnp.stack(out)


def describe(result: ShapeResult) -> list[str]:
    """Lines that print a calibration's outcome: the factors and the dimensions (mm)."""
    p, d = result.profile, result.dims
    out = [f"scale {p.scale:.4f} (widths, thicknesses), palm width x{p.palm_width:.4f}",
           f"hand length {d['hand_length']:.1f} mm (wrist crease to middle fingertip), palm length "
           f"{d['palm_length']:.1f} mm, knuckle span {d['knuckle_span']:.1f} mm",
           "digits (thumb CM to tip, fingers MP to tip): "
           + ", ".join(f"{k} {v:.1f}" for k, v in d["digit"].items()) + " mm"]
    L = d["lengths"]
    out.append("bones (mm): " + ", ".join(f"{n} {L[n]:.1f}" for n in LENGTH_BONES))
    out.append("knuckle offsets (x distal, y radial; mm): "
               + ", ".join(f"{f} {k[0]:+.1f} {k[1]:+.1f}" for f, k in zip(FINGERS, p.knuckles()))
               + "; thumb base " + " ".join(f"{x:+.1f}" for x in p.thumb_base()) + " mm, axes "
               + ", ".join(f"{n} {x:+.1f}" for n, x in zip(THUMB_AXES, p.thumb_axes())) + " deg")
    out.append(f"{len(result.poses)} frame(s), inside rate " + ", ".join(f"{x:.3f}" for x in result.inside)
               + f"; cost {result.cost[0][0]:.0f} -> {result.cost[-1][1]:.0f}; {result.time_s:.1f} s")
    return out
