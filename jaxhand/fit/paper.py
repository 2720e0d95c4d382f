"""The literal method (Ueda et al. 2001, §5, Fig. 8, Steps 3-7).

Per iteration: skin the hand; find the vertices outside the voxel model; give each an
attraction force toward the model (magnitude: its outside distance, see
``PaperSettings.force``); sum the torques ``((p - o) × f) · axis`` of the downstream
outside vertices per joint; turn every joint by the fixed step Δα in the direction of its
torque (clipped to the joint limits); move the wrist by a fixed step along the net force
and turn it by Δα about the net torque (unless frozen); stop when every vertex is inside
(``Out = 0``), when the inside rate passes the threshold, or at the iteration cap.

The identity that ties the two methods (docs/fitting.md): with the per-vertex penalty
``P(θ) = ½ Σ_v d(v_v(θ))²`` (:func:`jaxhand.fit.penalty.outside_penalty`) and the
attraction force ``f_v = -d_v ∇d(v_v)`` (length ``d_v`` toward the model when
``|∇d| = 1``), the literal torque about DOF ``j``, ``T_j = Σ_v ((p_v - o_j) × f_v) · a_j``
over the vertices downstream of ``j``, equals ``-∂P/∂θ_j``. Linear-blend vertices enter
with their downstream weight and position (see :func:`literal_torque`), so the identity is
exact, not approximate.

What it holds: :func:`attraction_forces`, :func:`literal_torque`, :func:`paper_step`, the
jitted :func:`paper_core` (one ``lax.scan`` with a static cap; iterations past the stop
repeat the final state, so batches of frames share one compiled loop) and
:func:`fit_paper`. The settings are in :mod:`jaxhand.fit.settings`, the penalty in
:mod:`jaxhand.fit.penalty`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..cpu_options import materialise, top_level_jit
from ..errors import FitError
from ..field import Field, field_direction, field_inside
from ..hand import HandModel, forward_kinematics, skin
from ..hand.model import blend_vertices, dof_frames
from .penalty import outside_distance
from .pose import FINGER_SLICE, WRIST_R, WRIST_T, check_pose, rotate_wrist
from .result import FitResult, fit_status
from .settings import PaperSettings

__all__ = ["attraction_forces", "literal_torque", "paper_step", "paper_core", "fit_paper"]


def attraction_forces(field: Field, verts, kind: str = "gradient"):
    """Per-vertex forces (V, 3) toward the model, zero for vertices inside.

    ``"gradient"``: ``-d ∇d`` (the exact negative gradient of ½d², used by the identity);
    ``"distance"``: ``d`` times the unit direction to the nearest model voxel (the
    paper's attraction with magnitude = distance); ``"unit"``: the unit direction.
    """
    if kind == "gradient":
        def half_sq(p):
            d = outside_distance(field, p[None])[0]
            return 0.5 * d * d
        return -jax.vmap(jax.grad(half_sq))(verts)
    d = outside_distance(field, verts)
    u = field_direction(field, verts)
    out = (d > 0)[:, None]
    if kind == "distance":
        return jnp.where(out, d[:, None] * u, 0.0)
    if kind == "unit":
        return jnp.where(out, u, 0.0)
    raise FitError(f"unknown force kind {kind!r}")


def literal_torque(model: HandModel, pose, forces):
    """The paper's torque per DOF (31,): ``T_j = Σ_v ((p_v - o_j) × f_v) · a_j``.

    For linear-blend vertices, each bone's share enters with its weight: ``p_v`` is the
    vertex as carried by the bones downstream of ``j`` (``Σ_b w_vb S_b x_v``, over those
    bones) and ``o_j`` is weighted by the same share. A rigidly attached vertex
    (``w = 1``) gives the paper's formula exactly.

    The wrist translation rows hold the net force; the wrist rotation rows the net torque
    about the wrist origin (world axes): the gradient with respect to a left-multiplied
    rotation increment, which equals the rotation-vector gradient at ``r = 0``.
    """
    kin = forward_kinematics(model, pose)
    W = model.weights  # (V, B)
    P = jnp.einsum("bij,vj->bvi", kin.skin_rot, model.verts) + kin.skin_t[:, None]
    # Per bone: Σ_v w_vb (P_bv × f_v) and Σ_v w_vb f_v.
    C = jnp.einsum("vb,bvi->bi", W, jnp.cross(P, forces[None]))
    Fb = W.T @ forces  # (B, 3)
    D = model.downstream  # (31, B)
    Cd = D @ C
    Fd = D @ Fb
    o, a = dof_frames(model, pose)
    T = jnp.sum(a * (Cd - jnp.cross(o, Fd)), axis=1)
    v = blend_vertices(model, kin)
    F = jnp.sum(forces, axis=0)
    tau = jnp.sum(jnp.cross(v - pose[WRIST_T], forces), axis=0)
    return T.at[WRIST_T].set(F).at[WRIST_R].set(tau)


def paper_step(model: HandModel, field: Field, pose, settings: PaperSettings):
    """One literal update: returns ``(new_pose, cost, inside_rate, n_out)`` for ``pose``."""
    v = skin(model, pose)
    d = outside_distance(field, v)
    inside = field_inside(field, v)
    f = attraction_forces(field, v, settings.force)
    f = jnp.where(inside[:, None], 0.0, f)
    # The forces computed once, into a buffer: fused into the torque's (bones, V, 3) cross
    # products, XLA's CPU emitters recomputed the field's sampling per bone (3x the step's
    # time on a two-grid field; docs/speed.md).
    f = materialise(field.origin[0] == field.origin[0], lambda f: f, f)
    T = literal_torque(model, pose, f)
    step = math.radians(settings.step_deg)
    fs = FINGER_SLICE
    new = pose.at[fs].add(step * jnp.sign(T[fs]))
    if settings.clip_limits:
        new = new.at[fs].set(jnp.clip(new[fs], model.lower[fs], model.upper[fs]))
    if not settings.freeze_wrist:
        F = T[WRIST_T]
        new = new.at[WRIST_T].add(settings.step_mm * F / jnp.maximum(jnp.linalg.norm(F), 1e-9))
        tau = T[WRIST_R]
        n = jnp.linalg.norm(tau)
        new = jnp.where(n > 1e-9, rotate_wrist(new, step * tau / jnp.maximum(n, 1e-9)), new)
    cost = 0.5 * jnp.sum(d * d)
    rate = jnp.mean(inside.astype(jnp.float32))
    n_out = jnp.sum(~inside)
    return new, cost, rate, n_out


@top_level_jit(static_argnames=("settings",))
def paper_core(model, field, pose0, settings: PaperSettings):
    """The jitted literal fit from ``pose0`` (31,): ``(pose, trace_pose (T, 31),
    trace_cost (T,), trace_inside (T,), iterations, done, ok)`` with ``T = max_iter + 1``
    (what :func:`fit_paper` wraps and :func:`jaxhand.fit.fit_batch` vmaps)."""
    def body(carry, _):
        pose, done, it = carry
        new, cost, rate, n_out = paper_step(model, field, pose, settings)
        stop = (n_out == 0) | (rate >= settings.inside_threshold)
        done_now = done | stop
        pose_next = jnp.where(done_now, pose, new)
        it_next = it + jnp.where(done_now, 0, 1)
        return (pose_next, done_now, it_next), (pose, cost, rate)

    # Row k of the trace is the state after k updates (row 0 = the start).
    (_, done, it), (tp, tc, tr) = jax.lax.scan(
        body, (pose0, jnp.array(False), jnp.array(0)), None, length=settings.max_iter + 1)
    pose = tp[-1]
    ok = jnp.all(jnp.isfinite(pose)) & jnp.all(jnp.isfinite(tc))
    return pose, tp, tc, tr, jnp.minimum(it, settings.max_iter), done, ok


def fit_paper(model: HandModel, field: Field, init_pose, settings: PaperSettings = PaperSettings()) -> FitResult:
    """Fit by the paper's force/torque step from ``init_pose`` (31,).

    Returns a :class:`FitResult` whose trace rows are iterations 0..max_iter (row 0 =
    the start). ``status``: ``"converged"`` (Out = 0 or threshold reached),
    ``"max_iter"``, or ``"nan"`` (``ok`` false).
    """
    p0 = check_pose(init_pose, "init_pose")
    pose, tp, tc, tr, it, done, ok = paper_core(model, field, p0, settings)
    ok_b = bool(ok)
    return FitResult(pose=pose, trace_pose=tp, trace_cost=tc, trace_inside=tr, iterations=it,
                     inside_rate=tr[-1], ok=ok_b, status=fit_status(bool(done), ok_b), method="paper")
