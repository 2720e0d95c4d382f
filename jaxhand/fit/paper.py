"""The literal method (Ueda et al. 2001, §5, Fig. 8, Steps 3-7).

Per iteration: skin the hand; find the vertices outside the voxel model; give each an
attraction force toward the model (magnitude: its outside distance, see
``PaperSettings.force``); sum the torques ``((p - o) × f) · axis`` of the downstream
outside vertices per joint; turn every joint by the fixed step Δα in the direction of its
torque (clipped to the joint limits); move the wrist by a fixed step along the net force
and turn it by Δα about the net torque (unless frozen); stop when every vertex is inside
(``Out = 0``), when the inside rate passes the threshold, or at the iteration cap.

One jitted ``lax.scan`` with a static cap; iterations past the stop repeat the final
state, so batches of frames (``vmap``) share one compiled loop.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from ..field import Field, field_inside
from ..hand import HandModel, skin
from .common import (FitResult, PaperSettings, attraction_forces, check_pose, literal_torque,
                     outside_distance, rotate_wrist)

__all__ = ["fit_paper", "paper_step"]


def paper_step(model: HandModel, field: Field, pose, settings: PaperSettings):
    """One literal update: returns ``(new_pose, cost, inside_rate, n_out)`` for ``pose``."""
    v = skin(model, pose)
    d = outside_distance(field, v)
    inside = field_inside(field, v)
    f = attraction_forces(field, v, settings.force)
    f = jnp.where(inside[:, None], 0.0, f)
    T = literal_torque(model, pose, f)
    step = math.radians(settings.step_deg)
    new = pose.at[6:].add(step * jnp.sign(T[6:]))
    if settings.clip_limits:
        new = new.at[6:].set(jnp.clip(new[6:], model.lower[6:], model.upper[6:]))
    if not settings.freeze_wrist:
        F = T[0:3]
        new = new.at[0:3].add(settings.step_mm * F / jnp.maximum(jnp.linalg.norm(F), 1e-9))
        tau = T[3:6]
        n = jnp.linalg.norm(tau)
        new = jnp.where(n > 1e-9, rotate_wrist(new, step * tau / jnp.maximum(n, 1e-9)), new)
    cost = 0.5 * jnp.sum(d * d)
    rate = jnp.mean(inside.astype(jnp.float32))
    n_out = jnp.sum(~inside)
    return new, cost, rate, n_out


@functools.partial(jax.jit, static_argnames=("settings",))
def _paper_core(model, field, pose0, settings: PaperSettings):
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
    pose, tp, tc, tr, it, done, ok = _paper_core(model, field, p0, settings)
    ok_b = bool(ok)
    status = "nan" if not ok_b else ("converged" if bool(done) else "max_iter")
    return FitResult(pose=pose, trace_pose=tp, trace_cost=tc, trace_inside=tr, iterations=it,
                     inside_rate=tr[-1], ok=ok_b, status=status, method="paper")
