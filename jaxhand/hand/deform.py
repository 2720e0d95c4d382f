"""The template deformation of a hand profile: :class:`ShapeParams` (a shape relative to
a template, zeros = the template) and :func:`reshape` (the template's rest geometry
deformed to that shape, jittable and differentiable), plus the bone-length bookkeeping
(:data:`LENGTH_BONES`, :func:`template_lengths`).

Each bone ``b`` maps its rest points by
``x -> o'_b + Q_b L_b (x - o_b) + δ_c ((x - o_b)·a_b) / ℓ_b`` with
``L_b = scale * F_b diag(λ_b, c_b, 1) F_b^T`` (``F_b`` its rest axes, ``λ_b`` its length
factor, ``c_b`` the palm-width factor on the palm and metacarpals, 1 elsewhere), ``Q_b``
its rest rotation (the thumb's base axes on the thumb's bones, identity elsewhere) and,
on a finger's metacarpal, a shear that carries its far end by its knuckle's offset
``δ_c`` (``a_b``, ``ℓ_b``: the metacarpal's axis and length). Joint centres follow,
``o'_b = o'_parent + Q_parent L_parent (o_b - o_parent) + δ_b`` (``δ_b``: a knuckle's or
the thumb base's offset, 0 elsewhere), and the rest axes turn, ``F'_b = Q_b F_b``, so the
thumb's joint axes turn with it. A vertex blends its bones' maps with its skinning weights.

The profiles and their files are :mod:`jaxhand.hand.profile`'s.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..cpu_options import top_level_jit
from ..geometry import rotvec_to_matrix
from .model import HandModel
from .skeleton import FINGERS

__all__ = ["LENGTH_BONES", "N_LENGTH", "THUMB_AXES", "ShapeParams", "reshape", "template_lengths"]

#: The bones with a length, in this order everywhere (profiles, parameter vectors).
LENGTH_BONES: tuple[str, ...] = (("thumb_meta", "thumb_prox", "thumb_dist")
                                 + tuple(f"{f}_{s}" for f in FINGERS for s in ("meta", "prox", "mid", "dist")))
N_LENGTH = len(LENGTH_BONES)
assert N_LENGTH == 19

#: The thumb's base axes, in order: spread (about the palm normal), tilt (palmward, about
#: the CM frame's ``y``), roll (pronation, about the metacarpal) -- offsets to
#: ``HandShape.thumb_spread_deg``, ``thumb_dip_deg``, ``thumb_roll_deg``.
THUMB_AXES = ("spread", "tilt", "roll")


def _bone_index(model: HandModel) -> dict:
    return {n: i for i, n in enumerate(model.bone_names)}


def _length_of_bones(names, parents, tip_bone, origin, tip_offset, xp):
    """Length of each bone in :data:`LENGTH_BONES`: the distance to its child's origin, or
    for a tip bone the distance to the fingertip."""
    idx = {n: i for i, n in enumerate(names)}
    tip_of = {b: k for k, b in enumerate(tip_bone)}
    child = {p: c for c, p in enumerate(parents) if p >= 0}
    out = []
    for n in LENGTH_BONES:
        b = idx[n]
        if b in tip_of:
            out.append(xp.linalg.norm(tip_offset[tip_of[b]]))
        else:
            out.append(xp.linalg.norm(origin[child[b]] - origin[b]))
    return xp.stack(out)


def template_lengths(template: HandModel) -> np.ndarray:
    """(19,) mm: the bone lengths of a model, in :data:`LENGTH_BONES` order."""
    return np.asarray(_length_of_bones(template.bone_names, template.parents, template.tip_bone,
                                       np.asarray(template.bone_origin, np.float64),
                                       np.asarray(template.tip_offset, np.float64), np), np.float64)


def _zeros(*shape):
    return lambda: jnp.zeros(shape, jnp.float32)


class ShapeParams(eqx.Module):
    """Shape parameters relative to a template (all 0 = the template): ``log_scale`` (),
    ``log_width`` () the palm-width factor, ``log_length`` (19,) the length factor of each
    bone in :data:`LENGTH_BONES` *on top of* the scale, as logarithms; ``knuckle`` (4, 2)
    mm per finger (index..little) the MP joint's offset ``(x distal, y radial)`` in the
    palm plane; ``thumb_base`` (3,) mm the thumb's CM joint offset; ``thumb_axes`` (3,)
    radians the thumb's base axes' offsets (:data:`THUMB_AXES`)."""

    log_scale: jnp.ndarray
    log_width: jnp.ndarray
    log_length: jnp.ndarray
    knuckle: jnp.ndarray = eqx.field(default_factory=_zeros(4, 2))
    thumb_base: jnp.ndarray = eqx.field(default_factory=_zeros(3))
    thumb_axes: jnp.ndarray = eqx.field(default_factory=_zeros(3))

    @staticmethod
    def zeros() -> "ShapeParams":
        return ShapeParams(jnp.zeros(()), jnp.zeros(()), jnp.zeros(N_LENGTH))


def _bone_factors(model: HandModel, p: ShapeParams):
    """Per bone (B, 3) axis factors ``(λ, c_y, c_z)`` in the bone's own frame (no scale)."""
    lam = jnp.exp(p.log_length)
    w = jnp.exp(p.log_width)
    one = jnp.ones(())
    meta = [LENGTH_BONES.index(f"{f}_meta") for f in FINGERS]
    rows = []
    for name in model.bone_names:
        if name == "palm":
            # The palm stretches with its metacarpals (their geometric mean) and widens.
            rows.append(jnp.stack([jnp.exp(jnp.mean(p.log_length[jnp.asarray(meta)])), w, one]))
        elif name in LENGTH_BONES:
            k = LENGTH_BONES.index(name)
            c = w if name.endswith("_meta") and name != "thumb_meta" else one
            rows.append(jnp.stack([lam[k], c, one]))
        else:  # the thumb's virtual CM bone (no length)
            rows.append(jnp.stack([one, one, one]))
    return jnp.stack(rows)


def _about(axis: int, angle):
    return rotvec_to_matrix(jnp.zeros(3, jnp.asarray(angle).dtype).at[axis].set(angle))


def _rest_rotations(template: HandModel, axes) -> jnp.ndarray:
    """(B, 3, 3) each bone's rest rotation ``Q_b`` for the thumb's base-axis offsets
    ``axes`` (spread, tilt, roll; rad). The template's thumb CM frame is
    ``F = Rz(spread) Ry(tilt)`` and its metacarpal's ``Rt = F Rx(-roll)`` (see
    :func:`~jaxhand.hand.skeleton.build_bones`), so the offsets give
    ``F' = Rz(ds) F Ry(dt)`` and ``Rt' = F' Rx(-roll - dr)``: exactly a template built
    with those angles."""
    bi = _bone_index(template)
    F = template.bone_frame[bi["thumb_cm"]]
    Rt = template.bone_frame[bi["thumb_meta"]]
    q_cm = _about(2, axes[0]) @ F @ _about(1, axes[1]) @ F.T
    q_meta = q_cm @ Rt @ _about(0, -axes[2]) @ Rt.T
    eye = jnp.eye(3, dtype=F.dtype)
    return jnp.stack([q_cm if n == "thumb_cm" else q_meta if n.startswith("thumb_") else eye
                      for n in template.bone_names])


def _offsets(template: HandModel, p: ShapeParams) -> jnp.ndarray:
    """(B, 3) mm: each bone's joint offset (a finger's proximal phalanx: its knuckle's;
    the thumb's CM bone: the thumb base's; 0 elsewhere)."""
    z = jnp.zeros(3, template.bone_origin.dtype)
    kn = {f"{f}_prox": jnp.concatenate([p.knuckle[k], jnp.zeros(1, p.knuckle.dtype)])
          for k, f in enumerate(FINGERS)}
    return jnp.stack([kn[n] if n in kn else p.thumb_base if n == "thumb_cm" else z
                      for n in template.bone_names])


def _shear_rows(template: HandModel) -> tuple[jnp.ndarray, tuple]:
    """(B, 3) per bone ``a_b / ℓ_b`` toward its knuckle child (0 where none) and, per
    bone, the index of that child (-1 where none)."""
    o = template.bone_origin
    bi = _bone_index(template)
    child = [-1] * len(template.bone_names)
    for f in FINGERS:
        child[bi[f"{f}_meta"]] = bi[f"{f}_prox"]
    z = jnp.zeros(3, o.dtype)
    d = [o[c] - o[b] if c >= 0 else z for b, c in enumerate(child)]
    return jnp.stack([v / jnp.sum(v * v) if c >= 0 else z for v, c in zip(d, child)]), tuple(child)


@top_level_jit
def reshape(template: HandModel, params: ShapeParams) -> HandModel:
    """The template deformed to the shape ``params`` (see the module docstring): new rest
    vertices, joint centres, thumb axes and fingertip offsets; weights, limits, faces and
    every static field are the template's. Jitted (its loop over the bones would be a few
    hundred one-by-one operations, ~7 s of compiling them on a first eager call); inside
    another ``jit`` it is traced inline. Differentiable in ``params``."""
    s = jnp.exp(params.log_scale)
    fac = _bone_factors(template, params) * s  # (B, 3)
    F = template.bone_frame  # (B, 3, 3), columns = axes
    o = template.bone_origin
    Q = _rest_rotations(template, params.thumb_axes)
    QL = jnp.einsum("bij,bjk,bk,blk->bil", Q, F, fac, F)  # Q F diag(fac) F^T
    off = _offsets(template, params)
    new_o = []
    for b, par in enumerate(template.parents):
        base = s * o[b] if par < 0 else new_o[par] + QL[par] @ (o[b] - o[par])
        new_o.append(base + off[b])
    new_o = jnp.stack(new_o)
    # A metacarpal's map carries its far end with its knuckle: a shear along its axis.
    rows, child = _shear_rows(template)
    shear = jnp.stack([off[c] if c >= 0 else jnp.zeros(3, off.dtype) for c in child])  # (B, 3)
    # Each vertex: Σ_b w_vb (o'_b + Q_b L_b (v - o_b) + δ_b (v - o_b)·a_b/ℓ_b).
    rel = template.verts[None, :, :] - o[:, None, :]  # (B, V, 3)
    along = jnp.einsum("bvj,bj->bv", rel, rows)
    moved = new_o[:, None, :] + jnp.einsum("bij,bvj->bvi", QL, rel) + along[:, :, None] * shear[:, None, :]
    verts = jnp.einsum("vb,bvi->vi", template.weights, moved)
    tb = jnp.asarray(template.tip_bone)
    tip = template.tip_offset * fac[tb]  # the offset lives in the tip bone's frame
    frame = jnp.einsum("bij,bjk->bik", Q, F)
    return eqx.tree_at(lambda m: (m.verts, m.bone_origin, m.bone_frame, m.tip_offset), template,
                       (verts.astype(template.verts.dtype), new_o.astype(template.bone_origin.dtype),
                        frame.astype(template.bone_frame.dtype), tip.astype(template.tip_offset.dtype)))
