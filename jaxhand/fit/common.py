"""What both fitters share: settings, the result type, the outside penalty, the literal
torque, and pose bookkeeping (free DOFs, limits, errors against a truth).

The identity that ties the two methods (docs/fitting.md): with the per-vertex penalty
``P(θ) = ½ Σ_v d(v_v(θ))²`` and the attraction force ``f_v = -d_v ∇d(v_v)`` (length
``d_v`` toward the model when ``|∇d| = 1``), the literal torque about DOF ``j``,
``T_j = Σ_v ((p_v - o_j) × f_v) · a_j`` over the vertices downstream of ``j``, equals
``-∂P/∂θ_j``. Linear-blend vertices enter with their downstream weight and position (see
:func:`literal_torque`), so the identity is exact, not approximate.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import FitError
from ..field import Field, field_direction, field_distance, field_inside
from ..hand import DOF_NAMES, N_DOF, HandModel, fingertips, forward_kinematics, skin
from ..geometry import matrix_to_rotvec_jax, rotvec_to_matrix
from ..hand.model import blend_vertices, dof_frames

__all__ = ["PaperSettings", "LMSettings", "FitResult", "outside_distance", "outside_penalty",
           "attraction_forces", "literal_torque", "inside_rate", "pose_errors", "free_dofs",
           "FINGER_DOFS", "ALL_DOFS", "METHODS", "needs_coverage"]

FINGER_DOFS = tuple(range(6, N_DOF))
ALL_DOFS = tuple(range(N_DOF))


#: The fitting methods, as named in settings, configs and the command line.
METHODS = ("paper", "lm")


def needs_coverage(method: str, settings) -> bool:
    """Whether ``method`` with its ``settings`` (:class:`LMSettings` for ``lm``) uses the
    silhouette coverage data (:func:`jaxhand.fit.make_coverage`)."""
    return method == "lm" and settings.objective == "full" and settings.w_cover > 0


def free_dofs(freeze_wrist: bool) -> tuple[int, ...]:
    return FINGER_DOFS if freeze_wrist else ALL_DOFS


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
        if self.force not in ("distance", "unit"):
            raise FitError(f"PaperSettings.force must be 'distance' or 'unit', got {self.force!r}")
        if self.max_iter < 1:
            raise FitError(f"PaperSettings.max_iter must be >= 1, got {self.max_iter}")


@dataclasses.dataclass(frozen=True)
class LMSettings:
    """The reformulation's settings.

    ``objective``: ``"paper"`` (the outside penalty alone) or ``"full"`` (plus the terms
    below); ``w_*`` are the weights of the residual groups (0 switches one off):
    ``w_out`` outside distance per vertex (mm), ``w_limit`` joint-limit violation (per
    degree), ``w_cover`` coverage: every silhouette contour sample should have a projected
    hand vertex near it (mm at the workspace, robustly capped at ``cover_cap_mm``), ``w_prior`` a weak pull toward the start pose
    (per degree), ``w_couple`` the DIP ≈ ⅔ PIP coupling (per degree), ``w_extend`` finger
    MP/PIP/DIP extension past straight (per degree; within the limits, but the silhouettes
    cannot tell a straight finger from a small MP-back/PIP-forward zig-zag). ``max_steps`` caps LM iterations (static); ``rtol``/``atol`` stop it.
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
    same accuracy at 256; see docs/fitting.md).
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

    def __post_init__(self):
        if self.objective not in ("paper", "full"):
            raise FitError(f"LMSettings.objective must be 'paper' or 'full', got {self.objective!r}")
        if self.max_steps < 1:
            raise FitError(f"LMSettings.max_steps must be >= 1, got {self.max_steps}")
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


class FitResult(eqx.Module):
    """A fit's outcome for one frame.

    ``pose`` (31,) radians/mm; ``trace_pose`` (T, 31), ``trace_cost`` (T,),
    ``trace_inside`` (T,) per iteration (row 0 is the start; rows past ``iterations`` repeat
    the final state; for ``lm`` with several start hypotheses the rows of the best
    hypothesis come first, then the polish's); ``iterations``; ``inside_rate`` final fraction of vertices inside;
    ``ok`` whether the method ended cleanly (no NaN, converged or at the cap);
    ``status`` a short text ("converged", "max_iter", "nan", ...); ``method``;
    ``time_ms`` per stage (set by the caller that measures).
    """

    pose: Any
    trace_pose: Any
    trace_cost: Any
    trace_inside: Any
    iterations: Any
    inside_rate: Any
    ok: Any
    status: str = eqx.field(static=True, default="")
    method: str = eqx.field(static=True, default="")
    time_ms: dict = eqx.field(static=True, default_factory=dict)

    def named_pose(self) -> dict:
        """The pose as ``{DOF name: value}`` in degrees / mm."""
        p = np.asarray(self.pose, np.float64)
        return {n: float(p[i]) if i < 3 else math.degrees(float(p[i])) for i, n in enumerate(DOF_NAMES)}


def outside_distance(field: Field, pts):
    """Distance (mm, >= 0) of points outside the voxel model; 0 inside."""
    return jnp.maximum(field_distance(field, pts), 0.0)


def outside_penalty(model: HandModel, field: Field, pose):
    """``P = ½ Σ_v d_v²`` over the surface vertices (mm²)."""
    d = outside_distance(field, skin(model, pose))
    return 0.5 * jnp.sum(d * d)


def inside_rate(model: HandModel, field: Field, pose):
    """Fraction of surface vertices inside the voxel model (the paper's Fig. 14)."""
    return jnp.mean(field_inside(field, skin(model, pose)).astype(jnp.float32))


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

    Rows 0-2 (wrist translation) hold the net force; rows 3-5 the net torque about the
    wrist origin (world axes): the gradient with respect to a left-multiplied rotation
    increment, which equals the rotation-vector gradient at ``r = 0``.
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
    tau = jnp.sum(jnp.cross(v - pose[0:3], forces), axis=0)
    return T.at[0:3].set(F).at[3:6].set(tau)


def pose_errors(pose, truth, model: HandModel | None = None) -> dict:
    """Errors of ``pose`` against ``truth`` (both (31,) or (T, 31)): per-DOF absolute
    angle error in degrees over the 25 finger DOFs (``per_dof_deg``), their mean and max,
    and the fingertip error in mm (mean over the 5 tips) when ``model`` is given."""
    p = np.asarray(pose, np.float64)
    t = np.asarray(truth, np.float64)
    err = np.degrees(np.abs(p[..., 6:] - t[..., 6:]))
    out = {"per_dof_deg": err, "mean_deg": err.mean(-1), "max_deg": err.max(-1)}
    if model is not None:
        tip = jax.vmap(lambda q: fingertips(model, q))
        a = np.asarray(tip(jnp.asarray(p.reshape(-1, N_DOF), jnp.float32)))
        b = np.asarray(tip(jnp.asarray(t.reshape(-1, N_DOF), jnp.float32)))
        e = np.linalg.norm(a - b, axis=-1).mean(-1)
        out["tip_mm"] = e.reshape(p.shape[:-1])
    return out


def check_pose(pose, what="pose"):
    p = np.asarray(pose)
    if p.shape != (N_DOF,):
        raise FitError(f"{what} must have shape ({N_DOF},) (one value per DOF in DOF_NAMES), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = [DOF_NAMES[i] for i in np.nonzero(~np.isfinite(p))[0]]
        raise FitError(f"{what} has NaN/inf in {bad}")
    return jnp.asarray(p, jnp.float32)


def rotate_wrist(pose, omega):
    """Left-multiply the wrist rotation by ``exp(omega)`` (world axis through the wrist)."""
    R = rotvec_to_matrix(omega) @ rotvec_to_matrix(pose[3:6])
    return pose.at[3:6].set(matrix_to_rotvec_jax(R))
