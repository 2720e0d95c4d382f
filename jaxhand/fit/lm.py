"""The reformulation: the outside-voxel penalty (plus optional terms) as nonlinear least
squares, solved by ``optimistix`` Levenberg-Marquardt through the same :func:`skin`.

Residual groups (``LMSettings``; ``objective="paper"`` keeps only the first):

* outside: ``w_out * d_v`` per surface vertex, ``d_v`` the outside distance (mm) -- the
  cost ``½ Σ d_v²`` whose negative gradient is the literal torque;
* limits: ``w_limit * (relu(θ - hi) + relu(lo - θ))`` per finger DOF, in degrees;
* coverage: for samples of the voxel model's surface, the (robust, capped) distance to
  the nearest hand vertex: the hull must be explained, so fingers cannot hide inside it;
* prior: ``w_prior * (θ - θ_start)`` in degrees, a weak pull that fixes the directions the
  silhouettes leave undetermined.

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
from ..hand import HandModel, skin
from ..errors import FitError
from .common import FitResult, LMSettings, check_pose, free_dofs, outside_distance

__all__ = ["fit_lm", "residuals", "Coverage", "make_coverage", "contour_samples", "N_CONTOUR"]

#: Silhouette contour samples per view in the coverage term (static).
N_CONTOUR = 96
_DEG = 180.0 / math.pi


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


def _coverage_residuals(cov: Coverage, v, cap):
    """Per contour sample: distance (mm) to the nearest projected vertex, robustly capped.
    The nearest vertex is chosen without gradient (an ICP-style assignment), so the
    Jacobian only flows through the assigned vertices."""
    from ..camera import Camera, project

    def one(K, d, R, t, pts, s):
        uv, _ = project(Camera(K, d, R, t), v)
        d2 = jnp.sum((jax.lax.stop_gradient(pts)[:, None, :] - jax.lax.stop_gradient(uv)[None]) ** 2, -1)
        j = jnp.argmin(d2, axis=1)
        e = uv[j] - pts
        r = jnp.sqrt(jnp.sum(e * e, -1) + 1e-6) * s
        return cap * jnp.tanh(r / cap)

    return jax.vmap(one)(cov.K, cov.dist, cov.R, cov.t, cov.points, cov.mm_per_px).reshape(-1)


class _Args(eqx.Module):
    model: HandModel
    field: Field
    base: jnp.ndarray  # (31,) pose the free DOFs are written into
    prior: jnp.ndarray  # (31,) start pose for the prior
    cover: Coverage
    w: jnp.ndarray  # (4,) weights: out, limit, cover, prior
    cap: jnp.ndarray  # coverage cap (mm)


def _pose_of(x, args: _Args, free):
    return args.base.at[jnp.asarray(free)].set(x)


def residuals(x, args: _Args, *, free, objective):
    """The residual vector for the free DOFs ``x``; concatenated groups (see module)."""
    pose = _pose_of(x, args, free)
    v = skin(args.model, pose)
    r = [args.w[0] * outside_distance(args.field, v)]
    if objective == "full":
        lo, hi = args.model.lower[6:], args.model.upper[6:]
        th = pose[6:]
        r.append(args.w[1] * _DEG * (jax.nn.relu(th - hi) + jax.nn.relu(lo - th)))
        r.append(args.w[2] * _coverage_residuals(args.cover, v, args.cap))
        r.append(args.w[3] * _DEG * (pose[6:] - args.prior[6:]))
    return jnp.concatenate(r)


@functools.partial(jax.jit, static_argnames=("settings",))
def _lm_core(model, field, pose0, cover, settings: LMSettings):
    free = free_dofs(settings.freeze_wrist)
    w = jnp.array([settings.w_out, settings.w_limit, settings.w_cover, settings.w_prior], jnp.float32)
    args = _Args(model, field, pose0, pose0, cover, w, jnp.asarray(settings.cover_cap_mm, jnp.float32))

    def fn(x, a):
        return residuals(x, a, free=free, objective=settings.objective), None

    solver = optx.LevenbergMarquardt(rtol=settings.rtol, atol=settings.atol,
                                     linear_solver=lx.Normal(lx.Cholesky()))
    x0 = pose0[jnp.asarray(free)]
    f_struct = jax.eval_shape(lambda: fn(x0, args)[0])
    tags = frozenset()
    state0 = solver.init(fn, x0, args, {}, f_struct, None, tags)

    def cost_rate(x):
        pose = _pose_of(x, args, free)
        v = skin(model, pose)
        d = outside_distance(field, v)
        r = residuals(x, args, free=free, objective=settings.objective)
        return 0.5 * jnp.sum(r * r), jnp.mean(field_inside(field, v).astype(jnp.float32))

    # The solver state holds closures (linear operators) next to arrays: carry the arrays
    # through the scan and close over the rest, which no step changes.
    dyn0, static = eqx.partition(state0, eqx.is_array)

    def body(carry, _):
        x, dyn, done, it = carry
        state = eqx.combine(dyn, static)
        c, rate = cost_rate(x)
        x2, state2, _ = solver.step(fn, x, args, {}, state, tags)
        term, result = solver.terminate(fn, x2, args, {}, state2, tags)
        bad = ~jnp.all(jnp.isfinite(x2))
        dyn2, _ = eqx.partition(state2, eqx.is_array)
        x_next = jnp.where(done, x, x2)
        dyn_next = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), dyn, dyn2)
        it_next = it + jnp.where(done, 0, 1)
        done_next = done | term | bad
        return (x_next, dyn_next, done_next, it_next), (_pose_of(x, args, free), c, rate)

    (x, _, done, it), (tp, tc, tr) = jax.lax.scan(
        body, (x0, dyn0, jnp.array(False), jnp.array(0)), None, length=settings.max_steps + 1)
    pose = tp[-1]
    ok = jnp.all(jnp.isfinite(pose)) & jnp.all(jnp.isfinite(tc))
    return pose, tp, tc, tr, jnp.minimum(it, settings.max_steps), done, ok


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
