"""The ``lm`` fitter's objective: its residual vector and explicit Jacobian, with named
weights. (Named ``objective``, not ``residuals``: ``jaxhand.fit.residuals`` is the function.)

Residual groups (``LMSettings``; ``objective="paper"`` keeps only the first), in this
order:

* outside: ``w.out * d_v`` per surface vertex, ``d_v`` the outside distance (mm) -- the
  cost ``½ Σ d_v²`` whose negative gradient is the literal torque (with ``out_rows``, the
  largest ``d_v`` only);
* limits: ``w.limit * (relu(θ - hi) + relu(lo - θ))`` per finger DOF, in degrees;
* coverage: per 2-D contour sample of every silhouette (:mod:`jaxhand.fit.coverage`), the
  (robust, capped) distance in mm at the workspace to the nearest projected hand vertex
  (or forearm-stub point): the silhouette must be explained, so fingers cannot hide
  inside the hull;
* prior: ``w.prior * (θ - θ_start) * 90° / range`` in degrees, a weak pull that fixes the
  directions the silhouettes leave undetermined;
* coupling: ``w.couple * (θ_DIP - ⅔ θ_PIP)`` in degrees per finger, the DIP-PIP coupling of
  real fingers, which removes the "bent at the wrong joint" minima a hull allows;
* extension: ``w.extend * relu(-θ)`` in degrees for the finger MP/PIP/DIP flexions: a
  straight finger seen from the side lies in front of or behind the others, so a small
  zig-zag (MP back, PIP forward) explains the silhouettes as well; this picks straight;
* silhouette (``sil_rows`` > 0): ``w.sil`` times the 2-D distance (mm at the workspace)
  by which a hand vertex projects outside a mask, the largest ``sil_rows`` over every
  view: the outside group measured on the pixels themselves, exact where the voxel hull
  is one voxel coarse (a finger next to another, a fist's fat hull).

What it holds: :class:`Weights` (traced), :class:`ResidualArgs`, :func:`residual_args`,
the pose terms as values with their Jacobians (:func:`limit_term`, :func:`prior_term`,
:func:`coupling_term`, :func:`extension_term`; the shape calibration uses the first three
too), :func:`residuals`, :func:`residuals_and_jacobian` and :func:`explicit_residuals`
(the function LM linearises). The solve is in :mod:`jaxhand.fit.lm`, the coverage data in
:mod:`jaxhand.fit.coverage`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..field import Field, field_value_and_grad
from ..hand import HandModel, forward_kinematics
from ..hand.model import blend_vertices, skin_pose_jacobian
from ..hand.skeleton import N_DOF
from .coverage import (ASSIGN_STRIDE, FOREARM_PART, Coverage, assign_projected, candidate_parts, coverage_candidates,
                       coverage_terms, image_value_and_grad, project_rows, project_views)
from .pose import DIP_DOFS, FINGER_DOFS, FINGER_SLICE, FLEX_DOFS, PIP_DOFS
from .settings import LMSettings

__all__ = ["DEG", "Weights", "ResidualArgs", "residual_args", "Term", "limit_term", "prior_term",
           "coupling_term", "extension_term", "residuals", "residuals_and_jacobian", "explicit_residuals", "N_PARTS"]

#: Degrees per radian: the angle terms are in degrees.
DEG = 180.0 / math.pi


class Weights(eqx.Module):
    """The residual groups' weights (traced scalars: a new weight does not recompile):
    ``out`` (per mm), ``limit``, ``cover`` (per mm), ``prior``, ``couple``, ``extend``
    (per degree), ``sil`` (per mm). See the module for the groups."""

    out: jnp.ndarray
    limit: jnp.ndarray
    cover: jnp.ndarray
    prior: jnp.ndarray
    couple: jnp.ndarray
    extend: jnp.ndarray
    sil: jnp.ndarray

    def __init__(self, out, limit, cover, prior, couple, extend, sil=0.0):
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        self.out, self.limit, self.cover = f(out), f(limit), f(cover)
        self.prior, self.couple, self.extend, self.sil = f(prior), f(couple), f(extend), f(sil)

    @classmethod
    def of(cls, s: LMSettings) -> "Weights":
        """The weights of :class:`LMSettings` ``s``."""
        return cls(s.w_out, s.w_limit, s.w_cover, s.w_prior, s.w_couple, s.w_extend, s.w_sil)


class ResidualArgs(eqx.Module):
    """What the residuals read besides the free DOFs: the hand, the field, ``base`` (31,)
    the pose the free DOFs are written into, ``prior`` (31,) the start pose of the prior,
    the coverage data, the :class:`Weights` and ``cap`` the coverage cap (mm)."""

    model: HandModel
    field: Field
    base: jnp.ndarray
    prior: jnp.ndarray
    cover: Coverage
    w: Weights
    cap: jnp.ndarray


def residual_args(model, field, base, prior, cover, settings: LMSettings) -> ResidualArgs:
    """:class:`ResidualArgs` with the weights and cap of ``settings``."""
    return ResidualArgs(model, field, base, prior, cover, Weights.of(settings),
                        jnp.asarray(settings.cover_cap_mm, jnp.float32))


class Term(NamedTuple):
    """A residual group: values ``r`` (R,) and their Jacobian ``J`` (R, 31) with respect to
    the pose."""

    r: jnp.ndarray
    J: jnp.ndarray


def limit_term(model: HandModel, pose, w) -> Term:
    """Joint-limit violation of every finger DOF, ``w.limit`` per degree."""
    fs = FINGER_SLICE
    E = jnp.eye(N_DOF, dtype=pose.dtype)[fs]
    lo, hi = model.lower[fs], model.upper[fs]
    th = pose[fs]
    slope = (th > hi).astype(pose.dtype) - (th < lo).astype(pose.dtype)
    return Term(w.limit * DEG * (jax.nn.relu(th - hi) + jax.nn.relu(lo - th)), w.limit * DEG * slope[:, None] * E)


def prior_term(model: HandModel, pose, start, w) -> Term:
    """Pull of every finger DOF toward ``start`` (31,), ``w.prior`` per degree scaled to a
    90° range."""
    fs = FINGER_SLICE
    E = jnp.eye(N_DOF, dtype=pose.dtype)[fs]
    rng_deg = DEG * (model.upper[fs] - model.lower[fs])
    sp = w.prior * DEG * (90.0 / rng_deg)
    return Term(sp * (pose[fs] - start[fs]), sp[:, None] * E)


def coupling_term(pose, w) -> Term:
    """DIP - ⅔ PIP of every finger, ``w.couple`` per degree."""
    Ef = jnp.eye(N_DOF, dtype=pose.dtype)
    pip, dip = jnp.asarray(PIP_DOFS), jnp.asarray(DIP_DOFS)
    return Term(w.couple * DEG * (pose[dip] - (2.0 / 3.0) * pose[pip]), w.couple * DEG * (Ef[dip] - (2.0 / 3.0) * Ef[pip]))


def extension_term(pose, w) -> Term:
    """Extension past straight of the finger MP/PIP/DIP flexions, ``w.extend`` per degree."""
    Ef = jnp.eye(N_DOF, dtype=pose.dtype)
    flex = jnp.asarray(FLEX_DOFS)
    th = pose[flex]
    return Term(w.extend * DEG * jax.nn.relu(-th), -w.extend * DEG * (th < 0).astype(pose.dtype)[:, None] * Ef[flex])


def _pose_of(x, args: ResidualArgs, free):
    return args.base.at[jnp.asarray(free)].set(x)


def residuals(x, args: ResidualArgs, *, free, objective, forearm=False, out_rows=0, sil_rows=0):
    """The residual vector for the free DOFs ``x`` (len(free),); concatenated groups (see
    the module). The values of :func:`residuals_and_jacobian` (its Jacobian is dead code
    here and is removed under ``jit``); ``jax.jacfwd`` of this is the reference the
    explicit Jacobian is tested against."""
    return residuals_and_jacobian(x, args, free=free, objective=objective, forearm=forearm,
                                  out_rows=out_rows, sil_rows=sil_rows)[0]


def _silhouette_rows(args: ResidualArgs, uv, vc, sil_rows: int):
    """The 2-D outside group: of every hand candidate (``vc`` (C, 3); ``uv`` (N, C, 2) its
    projections, without gradient, for the choice) in every view, the ``sil_rows``
    largest distances outside the masks. Returns ``(candidate index (S,), value mm (S,),
    d value / d point (S, 3))``; the values are recomputed at the chosen points, so they
    carry the pose's gradient."""
    cov = args.cover
    n_v, n_c = uv.shape[:2]
    val, _ = image_value_and_grad(cov.outside, jnp.arange(n_v)[:, None], uv)  # (N, C)
    _, sid = jax.lax.top_k(val.reshape(-1), min(sil_rows, val.size))
    view, cid = sid // n_c, sid % n_c
    uv_s, Juv = project_rows(cov, view, vc[cid])  # (S, 2), (S, 2, 3)
    v_s, g_s = image_value_and_grad(cov.outside, view, uv_s)
    sc = cov.mm_per_px[view]
    return cid, sc * v_s, sc[:, None] * jnp.einsum("sc,scd->sd", g_s, Juv)


def _outside_rows(args: ResidualArgs, v, full: bool, out_rows: int):
    """The outside group's vertices: ``(ids, positions, distances, gradients, every
    vertex's distance)``, the ``out_rows`` largest distances only (objective ``full``; 0 =
    every vertex)."""
    val, g = field_value_and_grad(args.field, v)
    nv = v.shape[0]
    if full and 0 < out_rows < nv:
        _, oid = jax.lax.top_k(val, out_rows)
        return oid, v[oid], val[oid], g[oid], val
    return jnp.arange(nv), v, val, g, val


#: Parts of the hand model and its coverage candidates: 0 palm, 1-5 the digits (thumb
#: first), 6 the forearm stub.
N_PARTS = FOREARM_PART + 1


def _digit_parts(args: ResidualArgs, val, rc=None, assign=None, forearm=False):
    """What the hypotheses' pick reads of an evaluation (see ``lm.digit_costs``): per part
    the squared weighted outside distance of its vertices (N_PARTS,), and per contour
    sample its weighted coverage residual and the part of its assigned candidate (as
    float32), both (S,) (zeros without the coverage group)."""
    model, w = args.model, args.w
    d = w.out * jnp.maximum(val, 0.0)
    c_out = jax.ops.segment_sum(d * d, jnp.asarray(model.part), num_segments=N_PARTS)
    if rc is None:
        z = jnp.zeros((args.cover.points.shape[0] * args.cover.points.shape[1],), val.dtype)
        return c_out, z, z
    owner = jnp.asarray(candidate_parts(model, forearm))[assign.reshape(-1)].astype(val.dtype)
    return c_out, w.cover * rc.reshape(-1), owner


def residuals_and_jacobian(x, args: ResidualArgs, *, free, objective, forearm=False, out_rows=0, sil_rows=0,
                           parts=False):
    """:func:`residuals` and its Jacobian (R, len(free)), built explicitly from one forward
    kinematics pass and the analytic skinning Jacobian (``skin_pose_jacobian``) of only
    the vertices that have rows: the linear part optimistix materialises is then one small
    matrix product instead of a forward-mode pass through the skinning, the field and the
    projection per DOF. Equal to ``jax.jacfwd(residuals)`` (tested).

    ``out_rows`` (objective ``full``; 0 = every vertex): the outside group holds the
    ``out_rows`` largest outside distances only (``jax.lax.top_k``; the sum of the largest
    squares is continuous in the pose, and equals the full penalty while at most that many
    vertices are outside). ``sil_rows`` (objective ``full``; 0 = off): the 2-D silhouette
    group, the ``sil_rows`` largest outside-the-mask distances (mm at the workspace) of the
    hand candidates over every view (pixel-exact, where the voxel hull is coarse).
    ``parts``: also return, third, what the hypotheses' pick reads of this evaluation
    (:func:`_digit_parts`), so that it needs no evaluation of its own."""
    model, w = args.model, args.w
    fr = jnp.asarray(free)
    pose = _pose_of(x, args, free)
    kin = forward_kinematics(model, pose)
    v = blend_vertices(model, kin)
    nv = v.shape[0]
    full = objective == "full"
    oid, vo, val, g, val_all = _outside_rows(args, v, full, out_rows)
    ids, pos = [oid], [vo]
    if full:
        cand = coverage_candidates(model, pose, v, forearm)
        uv = project_views(args.cover, jax.lax.stop_gradient(cand))  # (N, C, 2)
        assign = assign_projected(args.cover, uv)  # (N, K)
        a = assign.reshape(-1)
        n_vc = -(-nv // ASSIGN_STRIDE)  # vertex candidates; the forearm stub's points follow
        pc = cand[a]  # (N*K, 3)
        ids.append(jnp.minimum(a, n_vc - 1) * ASSIGN_STRIDE)
        pos.append(pc)
        if sil_rows:
            sc, sval, sdv = _silhouette_rows(args, uv[:, :n_vc], cand[:n_vc], sil_rows)
            ids.append(sc * ASSIGN_STRIDE)
            pos.append(cand[sc])
    # One skinning Jacobian for every row that needs one (outside vertices, assigned
    # contour candidates); the wrist columns use the row's own position, so a forearm
    # stub point (rigid with the wrist) gets its wrist columns right and its finger
    # columns are zeroed below.
    Js = skin_pose_jacobian(model, pose, kin, jnp.concatenate(pos), rows=jnp.concatenate(ids))[fr]
    no = vo.shape[0]
    out = val > 0.0
    r = [w.out * jnp.maximum(val, 0.0)]
    J = [w.out * jnp.where(out[:, None], jnp.einsum("vc,fvc->vf", g, Js[:, :no]), 0.0)]
    if full:
        lim = limit_term(model, pose, w)
        r.append(lim.r)
        J.append(lim.J[:, fr])
        nc = a.shape[0]
        Jc = Js[:, no:no + nc]
        if forearm:  # the stub moves with the wrist only
            angle = jnp.asarray(np.isin(np.asarray(free), FINGER_DOFS))
            Jc = jnp.where(angle[:, None, None] & (a >= n_vc)[None, :, None], 0.0, Jc)
        rc, dv = coverage_terms(args.cover, pc.reshape(assign.shape + (3,)), args.cap)
        r.append(w.cover * rc.reshape(-1))
        J.append(w.cover * jnp.einsum("sd,fsd->sf", dv.reshape(-1, 3), Jc))
        for t in (prior_term(model, pose, args.prior, w), coupling_term(pose, w), extension_term(pose, w)):
            r.append(t.r)
            J.append(t.J[:, fr])
        if sil_rows:
            r.append(w.sil * sval)
            J.append(w.sil * jnp.einsum("sd,fsd->sf", sdv, Js[:, no + nc:]))
    if not parts:
        return jnp.concatenate(r), jnp.concatenate(J, 0)
    dp = _digit_parts(args, val_all, rc, assign, forearm) if full else _digit_parts(args, val_all)
    return jnp.concatenate(r), jnp.concatenate(J, 0), dp


# One traced program for every call with the same shapes and settings: an LM solve calls
# the residuals three times (the output's shape, the linearisation of the start, each
# step's) and a fit runs several solves; as a nested jit, JAX traces its body once and
# reuses the jaxpr (under vmap too), where inlined Python would be traced at each call.
_residuals_and_jacobian_jit = jax.jit(residuals_and_jacobian,
                                      static_argnames=("free", "objective", "forearm", "out_rows", "sil_rows",
                                                       "parts"))


def explicit_residuals(free, objective, forearm, out_rows=0, sil_rows=0, parts=False):
    """``residuals(x, args)`` as a ``custom_jvp`` whose tangent is the explicit Jacobian
    times the tangent (what LM's linearisation then stores). ``parts``: it returns
    ``(residuals, the pick's parts)`` (:func:`_digit_parts`; their tangent is zero), from
    the same evaluation."""
    kw = dict(free=tuple(free), objective=objective, forearm=bool(forearm), out_rows=int(out_rows),
              sil_rows=int(sil_rows), parts=bool(parts))

    @jax.custom_jvp
    def f(x, args):
        out = _residuals_and_jacobian_jit(x, args, **kw)
        return (out[0], out[2]) if parts else out[0]

    @f.defjvp
    def f_jvp(primals, tangents):
        x, args = primals
        dx, _ = tangents
        out = _residuals_and_jacobian_jit(x, args, **kw)
        if not parts:
            return out[0], out[1] @ dx
        return (out[0], out[2]), (out[1] @ dx, jax.tree.map(jnp.zeros_like, out[2]))

    return f
