"""The reformulation: the outside-voxel penalty (plus optional terms) as nonlinear least
squares, solved by ``optimistix`` Levenberg-Marquardt through the same :func:`skin`.

Residual groups (``LMSettings``; ``objective="paper"`` keeps only the first):

* outside: ``w_out * d_v`` per surface vertex, ``d_v`` the outside distance (mm) -- the
  cost ``½ Σ d_v²`` whose negative gradient is the literal torque;
* limits: ``w_limit * (relu(θ - hi) + relu(lo - θ))`` per finger DOF, in degrees;
* coverage: for samples of the voxel model's surface, the (robust, capped) distance to
  the nearest hand vertex: the hull must be explained, so fingers cannot hide inside it;
* prior: ``w_prior * (θ - θ_start) * 90° / range`` in degrees, a weak pull that fixes the directions the
  silhouettes leave undetermined;
* coupling: ``w_couple * (θ_DIP - ⅔ θ_PIP)`` in degrees per finger, the DIP-PIP coupling of
  real fingers, which removes the "bent at the wrong joint" minima a hull allows;
* extension: ``w_extend * relu(-θ)`` in degrees for the finger MP/PIP/DIP flexions: a
  straight finger seen from the side lies in front of or behind the others, so a small
  zig-zag (MP back, PIP forward) explains the silhouettes as well; this picks straight.

The solve runs optimistix's LM one ``step`` at a time inside a jitted ``lax.scan`` with a
static step cap, so the per-iteration trace (cost, inside rate, pose) comes out with the
solution and a batch of frames shares one compiled loop.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ..field import Field, field_inside
from ..hand import DOF_INDEX, FINGERS, HandModel, skin
from ..errors import FitError
from .common import FitResult, LMSettings, check_pose, free_dofs, outside_distance

__all__ = ["fit_lm", "residuals", "Coverage", "make_coverage", "contour_samples", "N_CONTOUR"]

#: Silhouette contour samples per view in the coverage term (static).
N_CONTOUR = 224
_DEG = 180.0 / math.pi
_PIP = tuple(DOF_INDEX[f"{f}_pip_flex"] for f in FINGERS)
_DIP = tuple(DOF_INDEX[f"{f}_dip_flex"] for f in FINGERS)
_FLEX = tuple(DOF_INDEX[f"{f}_{j}_flex"] for f in FINGERS for j in ("mp", "pip", "dip"))


class Coverage(eqx.Module):
    """What the coverage term needs: the stacked cameras and, per view, ``N_CONTOUR``
    points (px) sampled evenly along the silhouette's contours, and the mm per px at the
    workspace (to express the residual in mm)."""

    K: jnp.ndarray  # (N, 3, 3)
    dist: jnp.ndarray  # (N, 5)
    R: jnp.ndarray  # (N, 3, 3)
    t: jnp.ndarray  # (N, 3)
    points: jnp.ndarray  # (N, N_CONTOUR, 2)
    mm_per_px: jnp.ndarray  # (N,)


def contour_samples(mask, n: int = N_CONTOUR) -> np.ndarray:
    """``n`` points (n, 2) in px, evenly spaced along all contours of a mask (outer
    outlines and holes)."""
    import cv2

    m = (np.asarray(mask) > 0).astype(np.uint8)
    cs, _ = cv2.findContours(m, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    pts = np.concatenate([c[:, 0, :] for c in cs], 0).astype(np.float32) if cs else np.zeros((1, 2), np.float32)
    idx = np.linspace(0, len(pts), n, endpoint=False).astype(int)
    return pts[idx]


def make_coverage(masks, cameras, center=(0.0, 0.0, 0.0)) -> Coverage:
    """Build the coverage data of one frame from its masks (N, H, W) and cameras."""
    pts = np.stack([contour_samples(m) for m in masks])
    c = np.asarray(center, np.float64)
    mmpp = []
    for cam in cameras:
        z = float((np.asarray(cam.R, np.float64) @ c + np.asarray(cam.t, np.float64))[2])
        mmpp.append(max(z, 1.0) / float(cam.K[0, 0]))
    st = lambda f: jnp.stack([getattr(cm, f) for cm in cameras])
    return Coverage(st("K"), st("dist"), st("R"), st("t"), jnp.asarray(pts), jnp.asarray(mmpp, jnp.float32))


def empty_coverage(n_views: int = 1) -> Coverage:
    z = jnp.zeros
    return Coverage(jnp.tile(jnp.eye(3), (n_views, 1, 1)), z((n_views, 5)), jnp.tile(jnp.eye(3), (n_views, 1, 1)),
                    z((n_views, 3)).at[:, 2].set(1000.0), z((n_views, N_CONTOUR, 2)), jnp.ones(n_views))


def _project_views(cov: Coverage, v):
    from ..camera import Camera, project

    return jax.vmap(lambda K, d, R, t: project(Camera(K, d, R, t), v)[0])(cov.K, cov.dist, cov.R, cov.t)


#: Every ``_ASSIGN_STRIDE``-th vertex is a candidate for a contour sample's nearest vertex
#: (neighbouring vertices are a few mm apart, well under the coverage cap).
_ASSIGN_STRIDE = 2


def coverage_candidates(model: HandModel, pose, v, forearm: bool):
    """The points a contour sample may be explained by (C, 3): every ``_ASSIGN_STRIDE``-th
    surface vertex and, with ``forearm``, the forearm stub's points
    (:mod:`jaxhand.hand.forearm`; rigid with the wrist)."""
    cand = v[::_ASSIGN_STRIDE]
    if forearm:
        from ..hand.forearm import forearm_points, posed_forearm

        cand = jnp.concatenate([cand, posed_forearm(model, pose, forearm_points(model.shape.scale))])
    return cand


def candidate_parts(model: HandModel, forearm: bool) -> np.ndarray:
    """Part of every candidate (0 palm, 1 thumb, 2-5 fingers, 6 forearm stub)."""
    part = np.asarray(model.part)[::_ASSIGN_STRIDE]
    if forearm:
        from ..hand.forearm import forearm_points

        part = np.concatenate([part, np.full(len(forearm_points(model.shape.scale)), 6)])
    return part.astype(np.int32)


def assign_contours(cov: Coverage, cand):
    """Nearest projected candidate (N, N_CONTOUR) int32 of every contour sample.

    One integer min-reduction: the key packs the squared distance (quantised to ¼ px²,
    clamped far beyond the coverage cap) above the candidate's index, so the minimum key
    holds the nearest candidate (the first of those within ¼ px² of the nearest). XLA's
    CPU argmin (a variadic reduction) is ~5x slower; the layout (N, C, K) reduces over
    the middle axis, vectorised along the samples."""
    uv = _project_views(cov, cand)  # (N, C, 2)
    p = cov.points
    d2 = (p[:, None, :, 0] - uv[:, :, None, 0]) ** 2 + (p[:, None, :, 1] - uv[:, :, None, 1]) ** 2
    n = d2.shape[1]
    bits = max(1, (n - 1).bit_length())
    if bits > 16:
        raise FitError(f"assign_contours: {n} candidates is too many for the packed key")
    far = (2.0 ** (31 - bits) - 1.0) / 4.0  # px²: 512 px for the default ~1500 candidates
    key = (jnp.minimum(d2, far) * 4.0).astype(jnp.int32) * (2 ** bits) + jnp.arange(n, dtype=jnp.int32)[None, :, None]
    return jnp.min(key, 1) & (2 ** bits - 1)


def _coverage_residuals(cov: Coverage, cand, assign, cap):
    """Per contour sample: distance (mm at the workspace) to its assigned projected
    candidate, robustly capped (``cap * tanh(r / cap)``), flattened (N * K,). The
    assignment (nearest candidate) is made without gradient at every evaluation (so the
    cost is exact), and the Jacobian flows only through the assigned points."""
    return _coverage_terms(cov, cand[assign], cap)[0].reshape(-1)


def _coverage_terms(cov: Coverage, pts, cap):
    """The coverage residuals (N, K) of the assigned points ``pts`` (N, K, 3) and their
    gradients with respect to those points (N, K, 3) (unused by callers that need only
    the values, and then removed under ``jit``)."""
    uv, Juv = _project_jac(cov, pts)
    e = uv - cov.points
    nrm = jnp.sqrt(jnp.sum(e * e, -1) + 1e-6)
    sc = cov.mm_per_px[:, None]
    t = jnp.tanh(nrm * sc / cap)
    drc = (1.0 - t ** 2) * sc / nrm  # d rc / d e = drc * e
    return cap * t, jnp.einsum("nk,nkc,nkcd->nkd", drc, e, Juv)


class _Args(eqx.Module):
    model: HandModel
    field: Field
    base: jnp.ndarray  # (31,) pose the free DOFs are written into
    prior: jnp.ndarray  # (31,) start pose for the prior
    cover: Coverage
    w: jnp.ndarray  # (6,) weights: out, limit, cover, prior, couple, extend
    cap: jnp.ndarray  # coverage cap (mm)


def _pose_of(x, args: _Args, free):
    return args.base.at[jnp.asarray(free)].set(x)


def residuals(x, args: _Args, *, free, objective, forearm=False, out_rows=0):
    """The residual vector for the free DOFs ``x``; concatenated groups (see module). The
    values of :func:`residuals_and_jacobian` (its Jacobian is dead code here and is
    removed under ``jit``); ``jax.jacfwd`` of this is the reference the explicit Jacobian
    is tested against."""
    return residuals_and_jacobian(x, args, free=free, objective=objective, forearm=forearm,
                                  out_rows=out_rows)[0]


def _project_jac(cov: Coverage, pts):
    """Pixels (N, K, 2) of world points ``pts`` (N, K, 3) (one set per view) and their
    Jacobians d uv / d p (N, K, 2, 3)."""
    from ..camera import Camera, project

    def one(K, d, R, t, P):
        cam = Camera(K, d, R, t)
        f = lambda q: project(cam, q)[0]
        return f(P), jax.vmap(jax.jacfwd(f))(P)

    return jax.vmap(one)(cov.K, cov.dist, cov.R, cov.t, pts)


def residuals_and_jacobian(x, args: _Args, *, free, objective, forearm=False, out_rows=0):
    """:func:`residuals` and its Jacobian (R, len(free)), built explicitly from one forward
    kinematics pass and the analytic skinning Jacobian (``skin_pose_jacobian``) of only
    the vertices that have rows: the linear part optimistix materialises is then one small
    matrix product instead of a forward-mode pass through the skinning, the field and the
    projection per DOF. Equal to ``jax.jacfwd(residuals)`` (tested).

    ``out_rows`` (objective ``full``; 0 = every vertex): the outside group holds the
    ``out_rows`` largest outside distances only (``jax.lax.top_k``; the sum of the largest
    squares is continuous in the pose, and equals the full penalty while at most that many
    vertices are outside)."""
    from ..field import _trilinear
    from ..hand.model import blend_vertices, forward_kinematics, skin_pose_jacobian

    model = args.model
    fr = jnp.asarray(free)
    pose = _pose_of(x, args, free)
    kin = forward_kinematics(model, pose)
    v = blend_vertices(model, kin)
    val, g = _trilinear(args.field, v)
    nv = v.shape[0]
    full = objective == "full"
    if full and 0 < out_rows < nv:
        _, oid = jax.lax.top_k(val, out_rows)
        val, g, vo = val[oid], g[oid], v[oid]
    else:
        oid, vo = jnp.arange(nv), v
    ids, pos = [oid], [vo]
    if full:
        cand = coverage_candidates(model, pose, v, forearm)
        assign = assign_contours(args.cover, jax.lax.stop_gradient(cand))  # (N, K)
        a = assign.reshape(-1)
        n_vc = -(-nv // _ASSIGN_STRIDE)  # vertex candidates; the forearm stub's points follow
        pc = cand[a]  # (N*K, 3)
        ids.append(jnp.minimum(a, n_vc - 1) * _ASSIGN_STRIDE)
        pos.append(pc)
    # One skinning Jacobian for every row that needs one (outside vertices, assigned
    # contour candidates); the wrist columns use the row's own position, so a forearm
    # stub point (rigid with the wrist) gets its wrist columns right and its finger
    # columns are zeroed below.
    Js = skin_pose_jacobian(model, pose, kin, jnp.concatenate(pos), rows=jnp.concatenate(ids))[fr]
    no = vo.shape[0]
    out = val > 0.0
    r = [args.w[0] * jnp.maximum(val, 0.0)]
    J = [args.w[0] * jnp.where(out[:, None], jnp.einsum("vc,fvc->vf", g, Js[:, :no]), 0.0)]
    if full:
        E = jnp.eye(31, dtype=x.dtype)[6:][:, fr]  # d pose[6:] / d x
        lo, hi = model.lower[6:], model.upper[6:]
        th = pose[6:]
        r.append(args.w[1] * _DEG * (jax.nn.relu(th - hi) + jax.nn.relu(lo - th)))
        slope = (th > hi).astype(x.dtype) - (th < lo).astype(x.dtype)
        J.append(args.w[1] * _DEG * slope[:, None] * E)
        Jc = Js[:, no:]
        if forearm:  # the stub moves with the wrist only
            angle = jnp.asarray(np.asarray(free) >= 6)
            Jc = jnp.where(angle[:, None, None] & (a >= n_vc)[None, :, None], 0.0, Jc)
        rc, dv = _coverage_terms(args.cover, pc.reshape(assign.shape + (3,)), args.cap)
        r.append(args.w[2] * rc.reshape(-1))
        J.append(args.w[2] * jnp.einsum("sd,fsd->sf", dv.reshape(-1, 3), Jc))
        rng_deg = _DEG * (model.upper[6:] - model.lower[6:])
        sp = args.w[3] * _DEG * (90.0 / rng_deg)
        r.append(sp * (th - args.prior[6:]))
        J.append(sp[:, None] * E)
        pip = jnp.asarray(_PIP)
        dip = jnp.asarray(_DIP)
        r.append(args.w[4] * _DEG * (pose[dip] - (2.0 / 3.0) * pose[pip]))
        Ef = jnp.eye(31, dtype=x.dtype)[:, fr]
        J.append(args.w[4] * _DEG * (Ef[dip] - (2.0 / 3.0) * Ef[pip]))
        flex = jnp.asarray(_FLEX)
        th_f = pose[flex]
        r.append(args.w[5] * _DEG * jax.nn.relu(-th_f))
        J.append(-args.w[5] * _DEG * (th_f < 0).astype(x.dtype)[:, None] * Ef[flex])
    return jnp.concatenate(r), jnp.concatenate(J, 0)


def _explicit_fn(free, objective, forearm, out_rows=0):
    """``residuals`` as a ``custom_jvp`` whose tangent is the explicit Jacobian times the
    tangent (what LM's linearisation then stores)."""

    @jax.custom_jvp
    def f(x, args):
        return residuals_and_jacobian(x, args, free=free, objective=objective, forearm=forearm,
                                      out_rows=out_rows)[0]

    @f.defjvp
    def f_jvp(primals, tangents):
        x, args = primals
        dx, _ = tangents
        r, J = residuals_and_jacobian(x, args, free=free, objective=objective, forearm=forearm,
                                      out_rows=out_rows)
        return r, J @ dx

    return f


def _solve(model, field, pose0, prior, cover, settings: LMSettings, max_steps: int):
    """LM from ``pose0`` for at most ``max_steps`` steps. Returns (pose, trace pose/cost
    (max_steps + 1 rows), iterations, done)."""
    free = free_dofs(settings.freeze_wrist)
    w = jnp.array([settings.w_out, settings.w_limit, settings.w_cover, settings.w_prior,
                   settings.w_couple, settings.w_extend], jnp.float32)
    cap = jnp.asarray(settings.cover_cap_mm, jnp.float32)
    res = _explicit_fn(free, settings.objective, settings.forearm, settings.out_rows)

    def fn(x, a):
        return res(x, a), None

    args = _Args(model, field, pose0, prior, cover, w, cap)

    solver = optx.LevenbergMarquardt(rtol=settings.rtol, atol=settings.atol,
                                     linear_solver=lx.Normal(lx.Cholesky()))
    tags = frozenset()
    x0 = pose0[jnp.asarray(free)]
    f_struct = jax.eval_shape(lambda: fn(x0, args)[0])
    state0 = solver.init(fn, x0, args, {}, f_struct, None, tags)
    # The solver state holds closures (linear operators) next to arrays: carry the arrays
    # through the scan and close over the rest, which no step changes.
    dyn0, static = eqx.partition(state0, eqx.is_array)

    def advance(x, dyn, cost):
        state = eqx.combine(dyn, static)
        x2, state2, _ = solver.step(fn, x, args, {}, state, tags)
        term, _ = solver.terminate(fn, x2, args, {}, state2, tags)
        # ``state2.f_info`` holds the residuals at ``x2`` (the last accepted point).
        cost2 = 0.5 * jnp.sum(state2.f_info.residual ** 2)
        bad = ~(jnp.all(jnp.isfinite(x2)) & jnp.isfinite(cost2))
        dyn2, _ = eqx.partition(state2, eqx.is_array)
        return x2, dyn2, cost2, term | bad

    def body(carry, _):
        x, dyn, cost, done, it = carry
        # Once done, the step is skipped (a real branch for one frame; under ``vmap`` both
        # sides run and the select keeps the finished lane's state).
        x2, dyn2, cost2, stop = jax.lax.cond(done, lambda: (x, dyn, cost, jnp.array(True)),
                                             lambda: advance(x, dyn, cost))
        it_next = it + jnp.where(done, 0, 1)
        return (x2, dyn2, cost2, done | stop, it_next), (x2, cost2)

    # Step 1 evaluates the start (optimistix accepts its first step at ``y0``), so row k of
    # the trace is the state after k updates (accepted or rejected), row 0 the start.
    carry0 = (x0, dyn0, jnp.array(jnp.inf, jnp.float32), jnp.array(False), jnp.array(-1))
    (x, _, _, done, it), (tx, tc) = jax.lax.scan(body, carry0, None, length=max_steps + 1)
    tp = jax.vmap(lambda xi: _pose_of(xi, args, free))(tx)
    return tp[-1], tp, tc, jnp.clip(it, 0, max_steps), done


def _inside_rates(model, field, tp):
    """Inside rate (T,) of every trace pose (T, 31): computed once for the kept trace."""
    return jax.vmap(lambda p: jnp.mean(field_inside(field, skin(model, p)).astype(jnp.float32)))(tp)


def _digit_costs(model, field, hp, cover, settings):
    """Per hypothesis and digit (thumb, index, middle, ring, little) data cost (K, 5) of
    the hypotheses ``hp`` (K, 31): squared outside distances of the digit's vertices plus
    squared coverage residuals of the contour samples *attributed* to the digit.

    A sample is attributed to the digit that explains it best in any hypothesis (the
    digit of its nearest candidate in the hypothesis where it is nearest), the same for
    every hypothesis: a digit curled into the palm's hull then pays for the silhouette it
    leaves unexplained (attributing by each hypothesis' own nearest candidate would give
    that digit no samples and a cost near zero)."""
    part = jnp.asarray(model.part)
    cpart = jnp.asarray(candidate_parts(model, settings.forearm))

    def one(pose):
        v = skin(model, pose)
        d = settings.w_out * outside_distance(field, v)
        c_out = jax.ops.segment_sum(d * d, part, num_segments=7)
        cand = coverage_candidates(model, pose, v, settings.forearm)
        assign = assign_contours(cover, cand)
        rc = settings.w_cover * _coverage_residuals(cover, cand, assign, settings.cover_cap_mm)
        return c_out, rc, cpart[assign].reshape(-1)

    c_out, rc, owner = jax.vmap(one)(hp)  # (K, 7), (K, S), (K, S)
    best = jnp.argmin(rc, axis=0)  # (S,) the hypothesis explaining each sample best
    attr = jnp.take_along_axis(owner, best[None], axis=0)[0]
    onehot = jax.nn.one_hot(attr, 7, dtype=rc.dtype)  # (S, 7)
    return (c_out + (rc * rc) @ onehot)[:, 1:6]


_DIGIT_DOFS = (tuple(range(6, 11)),) + tuple(tuple(range(11 + 5 * k, 16 + 5 * k)) for k in range(4))


def _curl_start(model, pose0, c):
    """``pose0`` with every flexion DOF moved a fraction ``c`` of its upper limit (a
    number), or ``c = (a, b)``: the proximal flexions (finger MP, thumb CM abduction and
    MP) by ``a`` and the distal ones (PIP, DIP, thumb IP) by ``b``."""
    a, b = (c, c) if isinstance(c, (int, float)) else (float(c[0]), float(c[1]))
    out = pose0
    for names, frac in ((_PROXIMAL, a), (_DISTAL, b)):
        if frac:
            flex = jnp.asarray([DOF_INDEX[n] for n in names])
            hi = model.upper[flex]
            out = out.at[flex].set(jnp.clip(pose0[flex] + frac * hi, model.lower[flex], hi))
    return out


_PROXIMAL = tuple([f"{f}_mp_flex" for f in FINGERS] + ["thumb_cm_abd", "thumb_mp_flex"])
_DISTAL = tuple([f"{f}_{j}" for f in FINGERS for j in ("pip_flex", "dip_flex")] + ["thumb_ip_flex"])


def _hypotheses_round(model, field, center, prior, cover, settings, curls, hsteps, polish_steps):
    """Every digit curled by each entry of ``curls`` from ``center`` (see
    :func:`_curl_start`), solved in one batch for ``hsteps``; per digit the hypothesis that
    explains that digit's data best; the combination polished for ``polish_steps``.
    Returns the pose and the traces (the best hypothesis's rows, then the polish's)."""
    starts = jnp.stack([_curl_start(model, center, c) for c in curls])
    hp, htp, htc, hit, _ = jax.vmap(
        lambda s0: _solve(model, field, s0, prior, cover, settings, hsteps))(starts)
    costs = _digit_costs(model, field, hp, cover, settings)  # (K, 5)
    best_total = jnp.argmin(htc[:, -1])
    combined = hp[best_total]
    pick = jnp.argmin(costs, axis=0)  # (5,)
    for k, dofs in enumerate(_DIGIT_DOFS):
        idx = jnp.asarray(dofs)
        combined = combined.at[idx].set(hp[pick[k]][idx])
    pose, tp2, tc2, it2, done = _solve(model, field, combined, prior, cover, settings, polish_steps)
    return (pose, jnp.concatenate([htp[best_total], tp2]), jnp.concatenate([htc[best_total], tc2]),
            hit[best_total] + it2, done)


@functools.partial(jax.jit, static_argnames=("settings",))
def _lm_core(model, field, pose0, cover, settings: LMSettings):
    curls = tuple(settings.starts) if settings.objective == "full" else (0.0,)
    if len(curls) == 1:
        start = _curl_start(model, pose0, curls[0])
        pose, tp, tc, it, done = _solve(model, field, start, pose0, cover, settings, settings.max_steps)
    else:
        # Hypotheses: every digit curled by each fraction, solved in one batch; then per
        # digit the hypothesis that explains that digit's data best, and a polish.
        pose, tp, tc, it, done = _hypotheses_round(model, field, pose0, pose0, cover, settings, curls,
                                                   settings.start_steps, settings.max_steps)
    if settings.objective == "full" and settings.refine:
        # A second round around the result: digits that settled in a wrong valley (bent at
        # the wrong joint, curled too far) get nearby alternatives.
        pose, tp2, tc2, it2, done = _hypotheses_round(
            model, field, pose, pose0, cover, settings, ((0.0, 0.0),) + tuple(settings.refine),
            settings.refine_steps, settings.refine_polish)
        tp, tc = jnp.concatenate([tp, tp2]), jnp.concatenate([tc, tc2])
        it = it + it2
    tr = _inside_rates(model, field, tp)
    ok = jnp.all(jnp.isfinite(pose)) & jnp.all(jnp.isfinite(tc))
    return pose, tp, tc, tr, it, done, ok


def fit_lm(model: HandModel, field: Field, init_pose, settings: LMSettings = LMSettings(), *,
           coverage: Coverage | None = None) -> FitResult:
    """Fit by Levenberg-Marquardt from ``init_pose`` (31,).

    ``coverage``: the silhouette data of the coverage term (:func:`make_coverage`);
    required when ``settings.objective == "full"`` and ``w_cover > 0``. ``status``:
    ``"converged"``, ``"max_iter"`` or ``"nan"`` (a NaN in the residuals or the Jacobian
    ended the solve; ``ok`` false).
    """
    p0 = check_pose(init_pose, "init_pose")
    if coverage is None:
        if settings.objective == "full" and settings.w_cover > 0:
            raise FitError("fit_lm: the coverage term needs `coverage=make_coverage(masks, cameras)` "
                           "(or set w_cover=0 / objective='paper')")
        coverage = empty_coverage()
    pose, tp, tc, tr, it, done, ok = _lm_core(model, field, p0, coverage, settings)
    ok_b = bool(ok)
    status = "nan" if not ok_b else ("converged" if bool(done) else "max_iter")
    return FitResult(pose=pose, trace_pose=tp, trace_cost=tc, trace_inside=tr, iterations=it,
                     inside_rate=tr[-1], ok=ok_b, status=status, method="lm")
