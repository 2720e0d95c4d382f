"""``HandModel`` (the rest geometry as a pytree) and ``skin``: the one skinning function.

Every place that needs vertices from a pose (the simulator, both fitters, plots, exports)
calls :func:`skin`. Kinematics walk a static parent list in topological order.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import matrix_to_rotvec, rotvec_to_matrix, so3_left_jacobian
from .mesh import build_mesh
from .skeleton import (DIGITS, DOF_NAMES, N_DOF, HandShape, build_bones, joint_limits,
                       tip_bones)

__all__ = ["HandModel", "default_hand", "build_hand", "mirror_hand", "skin", "skin_pose_jacobian", "forward_kinematics",
           "blend_vertices", "joint_positions", "fingertips", "dof_frames", "rotvec_to_matrix",
           "matrix_to_rotvec", "Kinematics", "StaticArray"]


class StaticArray:
    """A read-only numpy array usable as a static (hashable) pytree field."""

    __slots__ = ("a", "_h")

    def __init__(self, a):
        a = np.array(a)
        a.setflags(write=False)
        self.a = a
        self._h = hash((a.shape, a.dtype.str, a.tobytes()))

    def __hash__(self):
        return self._h

    def __eq__(self, other):
        return isinstance(other, StaticArray) and self._h == other._h and np.array_equal(self.a, other.a)


class HandModel(eqx.Module):
    """A hand at pose 0 plus its bone tree.

    Arrays (float32): ``verts`` (V, 3) rest vertices in the hand frame (mm), ``weights``
    (V, B) linear-blend weights (rows sum to 1), ``bone_origin`` (B, 3) and ``bone_frame``
    (B, 3, 3) joint centres and axes at pose 0, ``tip_offset`` (5, 3) fingertip in its last
    bone's frame, ``lower``/``upper`` (31,) joint limits, ``mirror`` (3,) the hand-frame
    reflection (``(1, -1, 1)`` for a left hand).
    Static: the faces (F, 3) as a hashable numpy wrapper, ``parents``, ``bone_dofs`` (which
    bone and local axis each angle DOF turns), ``bone_names``, ``tip_bone``, ``shape`` (the
    right-hand :class:`HandShape` the mesh was built from), ``part_static``. ``side`` and
    ``faces`` (in this side's winding) are properties: a left hand differs from a right one
    only in ``mirror``, so both share every compiled function.
    """

    verts: jnp.ndarray
    weights: jnp.ndarray
    bone_origin: jnp.ndarray
    bone_frame: jnp.ndarray
    tip_offset: jnp.ndarray
    lower: jnp.ndarray
    upper: jnp.ndarray
    mirror: jnp.ndarray
    downstream: jnp.ndarray  # (31, B) 1 where bone b is turned by DOF d
    faces_static: StaticArray = eqx.field(static=True)  # the right-hand (unmirrored) winding
    parents: tuple = eqx.field(static=True)
    bone_dofs: tuple = eqx.field(static=True)  # per bone: ((dof, local axis, sign), ...)
    bone_names: tuple = eqx.field(static=True)
    tip_bone: tuple = eqx.field(static=True)
    shape: HandShape = eqx.field(static=True)  # of the right hand: the side is the mirror's
    part_static: StaticArray = eqx.field(static=True)

    @property
    def n_verts(self) -> int:
        return self.verts.shape[0]

    @property
    def side(self) -> str:
        """``"left"`` when the model is mirrored, else ``"right"`` (the side is data, not a
        static field, so a left and a right hand share every compiled fit)."""
        return "left" if float(np.asarray(self.mirror)[1]) < 0 else "right"

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) int32 triangle indices, outward-facing (counter-clockwise) for this side:
        a reflection turns the winding."""
        f = self.faces_static.a
        return f[:, ::-1] if self.side == "left" else f

    @property
    def part(self) -> np.ndarray:
        """(V,) int: 0 palm, 1 thumb, 2..5 index..little."""
        return self.part_static.a

    @property
    def dof_names(self):
        return DOF_NAMES


def _orient_outward(verts, faces, part):
    """Flip each part's faces so its signed volume is positive (outward normals)."""
    faces = faces.copy()
    for p in np.unique(part):
        fm = np.isin(faces[:, 0], np.nonzero(part == p)[0])
        f = faces[fm]
        a, b, c = verts[f[:, 0]], verts[f[:, 1]], verts[f[:, 2]]
        vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
        if vol < 0:
            faces[fm] = f[:, ::-1]
    return faces


@functools.lru_cache(maxsize=16)
def build_hand(shape: HandShape = HandShape()) -> HandModel:
    """Build the hand model for a :class:`HandShape` (cached per shape)."""
    bones = build_bones(shape)
    verts, faces, weights, part = build_mesh(shape, bones)
    faces = _orient_outward(verts, faces, part)
    weights = weights / weights.sum(axis=1, keepdims=True)
    tips = tip_bones(bones)
    tip_off = []
    for d, b in zip(DIGITS, tips):
        bone = bones[b]
        # Fingertip = the farthest surface point along the last bone's axis.
        sel = np.nonzero(weights[:, b] > 0.5)[0]
        proj = (verts[sel] - bone.origin) @ bone.frame[:, 0]
        tip_world = verts[sel[np.argmax(proj)]]
        # Put the tip on the bone axis at that distance (a centre, not a side point).
        tip_world = bone.origin + proj.max() * bone.frame[:, 0]
        tip_off.append(bone.frame.T @ (tip_world - bone.origin))
    parents = tuple(b.parent for b in bones)
    down = np.zeros((N_DOF, len(bones)))
    for bi_, b in enumerate(bones):
        for d, _, _ in b.dofs:
            # bone bi_ and every descendant of it
            for bj in range(len(bones)):
                k = bj
                while k != -1:
                    if k == bi_:
                        down[d, bj] = 1.0
                        break
                    k = parents[k]
    lo, hi = joint_limits()
    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)
    mirror = np.array([1.0, -1.0, 1.0]) if shape.side == "left" else np.ones(3)
    return HandModel(
        verts=f32(verts), weights=f32(weights), bone_origin=f32(np.stack([b.origin for b in bones])),
        bone_frame=f32(np.stack([b.frame for b in bones])), tip_offset=f32(np.stack(tip_off)),
        lower=f32(np.where(np.isfinite(lo), lo, -1e9)), upper=f32(np.where(np.isfinite(hi), hi, 1e9)),
        mirror=f32(mirror), downstream=f32(down), faces_static=StaticArray(faces.astype(np.int32)), parents=parents,
        bone_dofs=tuple(b.dofs for b in bones), bone_names=tuple(b.name for b in bones),
        tip_bone=tuple(tips), shape=dataclasses.replace(shape, side="right"),
        part_static=StaticArray(part.astype(np.int32)))


def mirror_hand(model: HandModel) -> HandModel:
    """The same hand of the other side: a left hand is a right one reflected in its hand
    frame (``world = R(r) M x + t`` with ``M = diag(1, -1, 1)``), so this flips the mirror
    (the faces' winding follows) and keeps every other array and every static field (a
    profile's shape included): the mirror image shares the original's compiled fits."""
    flip = jnp.asarray([1.0, -1.0, 1.0], model.mirror.dtype)
    return dataclasses.replace(model, mirror=model.mirror * flip)


def default_hand(side: str = "right", scale: float = 1.0) -> HandModel:
    """The default adult hand (187 mm wrist crease to middle fingertip)."""
    return build_hand(dataclasses.replace(HandShape(), side=side, scale=float(scale)))


# ----------------------------------------------------------------------------------
# rotations


def _axis_rot(axis: int, ang):
    c, s = jnp.cos(ang), jnp.sin(ang)
    o, z = jnp.ones_like(ang), jnp.zeros_like(ang)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


# ----------------------------------------------------------------------------------
# kinematics


class Kinematics(eqx.Module):
    """World bone transforms for a pose: ``rot`` (B, 3, 3), ``origin`` (B, 3) (world mm),
    and the per-bone skinning transform ``skin_rot``/``skin_t`` mapping rest hand-frame
    points to world."""

    rot: jnp.ndarray
    origin: jnp.ndarray
    skin_rot: jnp.ndarray
    skin_t: jnp.ndarray


def forward_kinematics(model: HandModel, pose) -> Kinematics:
    """Walk the bone tree for ``pose`` (31,). Mirroring (left hand) is applied in the hand
    frame before the wrist transform, so angle semantics are the same for both sides."""
    pose = jnp.asarray(pose)
    if pose.shape != (N_DOF,):
        raise ValueError(f"pose must have shape ({N_DOF},), got {pose.shape}")
    Rw = rotvec_to_matrix(pose[3:6])
    tw = pose[0:3]
    M = jnp.diag(model.mirror)
    rots, origins = [], []
    for b, par in enumerate(model.parents):
        R0 = model.bone_frame[b]
        if par < 0:
            Rl = R0
            o = model.bone_origin[b]
            Rg, og = Rl, o
        else:
            Rp0 = model.bone_frame[par]
            rel_R = Rp0.T @ R0
            rel_o = Rp0.T @ (model.bone_origin[b] - model.bone_origin[par])
            Rg = rots[par] @ rel_R
            og = origins[par] + rots[par] @ rel_o
        for d, ax, sg in model.bone_dofs[b]:
            Rg = Rg @ _axis_rot(ax, sg * pose[d])
        rots.append(Rg)
        origins.append(og)
    rot_h = jnp.stack(rots)  # hand frame (right-handed model), posed
    org_h = jnp.stack(origins)
    # Mirror then wrist: world = Rw @ M @ x_hand + tw.
    A = Rw @ M
    rot_w = jnp.einsum("ij,bjk->bik", A, rot_h)
    org_w = org_h @ A.T + tw
    # Skinning transform: x_world = S_b (x_rest) with x_rest in the rest hand frame.
    # S_b = A @ G_b @ G_b(0)^-1:  rot = A R_b R0_b^T, t = A (o_b - R_b R0_b^T o0_b) + tw.
    rel = jnp.einsum("bij,bkj->bik", rot_h, model.bone_frame)
    srot = jnp.einsum("ij,bjk->bik", A, rel)
    st = (org_h - jnp.einsum("bij,bj->bi", rel, model.bone_origin)) @ A.T + tw
    return Kinematics(rot_w, org_w, srot, st)


def _skin_autodiff(model: HandModel, pose) -> jnp.ndarray:
    kin = forward_kinematics(model, pose)
    return blend_vertices(model, kin)


@jax.custom_jvp
def skin(model: HandModel, pose) -> jnp.ndarray:
    """Posed surface vertices (V, 3), world mm, for ``pose`` (31,): linear-blend skinning.

    The one skinning function of jaxhand. Jittable, ``vmap``-able over poses,
    differentiable everywhere (pose 0 included). Its derivative with respect to the pose
    is analytic (:func:`skin_pose_jacobian`, each DOF's column is ``axis × (p - o)``
    over its downstream share), which makes forward-mode Jacobians several times cheaper
    than tracing the kinematics; derivatives with respect to the model's arrays (for
    shape calibration) go through ordinary autodiff.
    """
    return _skin_autodiff(model, pose)


def skin_pose_jacobian(model: HandModel, pose, kin: Kinematics | None = None, verts=None, rows=None):
    """``∂ skin / ∂ pose`` as (31, V, 3): column ``d`` is the velocity of every vertex per
    unit of DOF ``d``. Angle DOFs: ``a_d × (Q_vd - ω_vd o_d)`` with ``ω_vd`` the vertex's
    weight on bones downstream of ``d`` and ``Q_vd`` its position carried by those bones;
    wrist translation: unit vectors; wrist rotation vector: ``(J_l(r) e_k) × (v - t)``.

    ``rows``: vertex indices (R,) to build only those rows, (31, R, 3); ``verts`` are then
    their posed positions (R, 3)."""
    pose = jnp.asarray(pose)
    kin = forward_kinematics(model, pose) if kin is None else kin
    W, X = (model.weights, model.verts) if rows is None else (model.weights[rows], model.verts[rows])
    if verts is None:
        verts = blend_vertices(model, kin) if rows is None else blend_vertices(model, kin)[rows]
    v = verts
    P = jnp.einsum("bij,vj->bvi", kin.skin_rot, X) + kin.skin_t[:, None]
    WP = W.T[:, :, None] * P  # (B, V, 3)
    Q = jnp.einsum("db,bvi->dvi", model.downstream, WP)  # (31, V, 3)
    om = model.downstream @ W.T  # (31, V)
    o, a = dof_frames(model, pose, kin)
    J = jnp.cross(a[:, None, :], Q - om[:, :, None] * o[:, None, :])
    nv = v.shape[0]
    Jt = jnp.broadcast_to(jnp.eye(3, dtype=v.dtype)[:, None, :], (3, nv, 3))
    w = so3_left_jacobian(pose[3:6]).T  # rows: world angular velocity per unit r_k
    Jr = jnp.cross(w[:, None, :], (v - pose[0:3])[None])
    return J.at[0:3].set(Jt).at[3:6].set(Jr)


def _is_zero(t):
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


def _skin_jvp(primals, tangents):
    model, pose = primals
    dmodel, dpose = tangents
    kin = forward_kinematics(model, pose)
    v = blend_vertices(model, kin)
    dv = jnp.zeros_like(v)
    if not _is_zero(dpose):
        J = skin_pose_jacobian(model, pose, kin, v)
        dv = dv + jnp.einsum("d,dvi->vi", dpose, J)
    leaves = jax.tree_util.tree_leaves(dmodel, is_leaf=_is_zero)
    if any(not _is_zero(leaf) for leaf in leaves):
        prim_leaves = jax.tree_util.tree_leaves(model)
        filled = [jnp.zeros_like(p) if _is_zero(t) else t for p, t in zip(prim_leaves, leaves)]
        dm = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(model), filled)
        _, dvm = jax.jvp(lambda m: _skin_autodiff(m, pose), (model,), (dm,))
        dv = dv + dvm
    return v, dv


skin.defjvp(_skin_jvp, symbolic_zeros=True)


def blend_vertices(model: HandModel, kin: Kinematics):
    """The posed vertices (V, 3) of a :func:`forward_kinematics` result: each vertex moved by
    the weight-blended transform of its bones (what :func:`skin` returns)."""
    B = kin.skin_rot.shape[0]
    T = jnp.concatenate([kin.skin_rot.reshape(B, 9), kin.skin_t], axis=1)  # (B, 12)
    Tv = model.weights @ T  # (V, 12): blended transforms
    Rv = Tv[:, :9].reshape(-1, 3, 3)
    return jnp.einsum("vij,vj->vi", Rv, model.verts) + Tv[:, 9:]


def joint_positions(model: HandModel, pose) -> jnp.ndarray:
    """Joint centres (B, 3) world mm: every bone's origin (the palm's is the wrist)."""
    return forward_kinematics(model, pose).origin


def fingertips(model: HandModel, pose) -> jnp.ndarray:
    """Fingertips (5, 3) world mm, in ``thumb, index, middle, ring, little`` order."""
    kin = forward_kinematics(model, pose)
    tb = jnp.asarray(model.tip_bone)
    return kin.origin[tb] + jnp.einsum("tij,tj->ti", kin.rot[tb], model.tip_offset)


def dof_frames(model: HandModel, pose, kin: Kinematics | None = None):
    """World origin (31, 3) and unit axis (31, 3) of every angle DOF's rotation (rows of
    the wrist DOFs are the wrist origin and world x/y/z). Used by the literal torque.
    ``kin``: the pose's :func:`forward_kinematics`, when the caller has it."""
    pose = jnp.asarray(pose)
    M = jnp.diag(model.mirror)
    kin = forward_kinematics(model, pose) if kin is None else kin
    orig = [jnp.zeros(3)] * N_DOF
    axes = [jnp.zeros(3)] * N_DOF
    for k in range(6):
        orig[k] = pose[0:3]
        axes[k] = jnp.eye(3)[k % 3]
    # Recompute the pre-DOF rotation of each bone to get the axis of each DOF in turn.
    for b, par in enumerate(model.parents):
        dofs = model.bone_dofs[b]
        if not dofs:
            continue
        # rot after all DOFs of bone b: kin.rot[b]; undo them from the last.
        Rg = kin.rot[b]
        for d, ax, sg in reversed(dofs):
            Rg = Rg @ _axis_rot(ax, sg * pose[d]).T
        # Now Rg is the bone's world frame before its own DOFs; apply them in order.
        for d, ax, sg in dofs:
            # The axis stays the same through its own rotation.
            a = sg * Rg[:, ax]
            # Mirroring flips handedness: the turn direction about a mirrored axis is
            # reversed, so the axis that gives dv/dtheta = axis x (v - o) is det(M) * a.
            axes[d] = a * jnp.linalg.det(M)
            orig[d] = kin.origin[b]
            Rg = Rg @ _axis_rot(ax, sg * pose[d])
    return jnp.stack(orig), jnp.stack(axes)
