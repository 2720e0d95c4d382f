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
from ..tracing import f32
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
# kinematics


class Kinematics(eqx.Module):
    """World bone transforms for a pose: ``rot`` (B, 3, 3), ``origin`` (B, 3) (world mm),
    and the per-bone skinning transform ``skin_rot``/``skin_t`` mapping rest hand-frame
    points to world."""

    rot: jnp.ndarray
    origin: jnp.ndarray
    skin_rot: jnp.ndarray
    skin_t: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class _Tree:
    """The bone tree's static tables, in breadth-first order (``bfs``: bone of each slot;
    ``back``: slot of each bone), for a kinematics walk that takes one batched step per
    depth instead of one per bone and DOF. ``levels``: per depth ``(start, stop, parents)``,
    its slice of the BFS order and its bones' parents' positions in the depth before
    (``None`` where they are that depth's bones in order). Per bone and
    DOF slot (``S`` slots, the most DOFs of a bone): the DOF's index and sign (0 for an
    empty slot, an identity turn), its local axis's generator ``K`` and ``K²`` (zero for an
    empty slot), and the DOFs' (bone, slot) in DOF order (``dof_ids``)."""

    bfs: np.ndarray
    back: np.ndarray
    root: np.ndarray  # (B,) bool, BFS order
    parent: np.ndarray  # (B,) parent's bone index (itself for a root), BFS order
    levels: tuple
    dof: np.ndarray  # (B, S) int, BFS order
    sign: np.ndarray  # (B, S) float32
    axis: np.ndarray  # (B, S) int
    K: np.ndarray  # (B, S, 3, 3)
    K2: np.ndarray
    dof_ids: np.ndarray  # (D,) the angle DOFs the tree turns
    dof_slot: np.ndarray  # (D, 2): each one's (BFS position, slot)


@functools.lru_cache(maxsize=32)
def _tree(parents: tuple, bone_dofs: tuple) -> _Tree:
    B = len(parents)
    depth = [0] * B
    for b, p in enumerate(parents):
        if p >= b:
            raise ValueError("the bone tree must list every parent before its children")
        depth[b] = 0 if p < 0 else depth[p] + 1
    bfs = np.asarray(sorted(range(B), key=lambda b: (depth[b], b)), np.int32)
    back = np.argsort(bfs).astype(np.int32)
    levels, plo = [], 0
    for d in range(max(depth) + 1):
        idx = np.nonzero(np.asarray(depth)[bfs] == d)[0]
        lo, hi = int(idx[0]), int(idx[-1]) + 1
        pos = None
        if d > 0:  # the parents' positions in the depth before
            pos = back[np.asarray([parents[b] for b in bfs[lo:hi]])] - plo
            if np.array_equal(pos, np.arange(len(pos))) and len(pos) == levels[-1][1] - levels[-1][0]:
                pos = None  # the same order: no gather
        levels.append((lo, hi, pos))
        plo = lo
    S = max(1, max(len(d) for d in bone_dofs))
    dof, sign, axis = np.zeros((B, S), np.int32), np.zeros((B, S), np.float32), np.zeros((B, S), np.int32)
    K, K2 = np.zeros((B, S, 3, 3), np.float32), np.zeros((B, S, 3, 3), np.float32)
    ids, slots = [], []
    for i, b in enumerate(bfs):
        for s, (d, ax, sg) in enumerate(bone_dofs[b]):
            g = np.zeros((3, 3), np.float32)
            j, k = (ax + 1) % 3, (ax + 2) % 3
            g[k, j], g[j, k] = 1.0, -1.0  # the generator of a turn about axis ``ax``
            dof[i, s], sign[i, s], axis[i, s], K[i, s], K2[i, s] = d, sg, ax, g, g @ g
            ids.append(d)
            slots.append((i, s))
    order = np.argsort(ids)
    par = np.asarray([parents[b] if parents[b] >= 0 else b for b in bfs], np.int32)
    return _Tree(bfs, back, np.asarray([parents[b] < 0 for b in bfs]), par, tuple(levels),
                 dof, sign, axis, K, K2, np.asarray(ids, np.int32)[order], np.asarray(slots, np.int32)[order])


def _mm(a, b):
    """Batched matrix products (..., 3, 3)."""
    return jnp.einsum("...ij,...jk->...ik", a, b)


def _mv(a, v):
    """Batched matrix-vector products (..., 3)."""
    return jnp.sum(a * v[..., None, :], axis=-1)


def _dof_turns(tree: _Tree, pose):
    """Every bone's DOF-slot rotation (B, S, 3, 3), BFS order (identity in an empty slot)."""
    th = pose[tree.dof] * tree.sign
    s, c = jnp.sin(th)[..., None, None], jnp.cos(th)[..., None, None]
    return jnp.eye(3, dtype=pose.dtype) + s * tree.K + (1.0 - c) * tree.K2


def forward_kinematics(model: HandModel, pose) -> Kinematics:
    """Walk the bone tree for ``pose`` (31,), one batched step per depth (the hand: 5).
    Mirroring (left hand) is applied in the hand frame before the wrist transform, so angle
    semantics are the same for both sides."""
    pose = jnp.asarray(pose)
    if pose.shape != (N_DOF,):
        raise ValueError(f"pose must have shape ({N_DOF},), got {pose.shape}")
    tree = _tree(model.parents, model.bone_dofs)
    R = _dof_turns(tree, pose)
    L = R[:, 0]
    for k in range(1, R.shape[1]):
        L = _mm(L, R[:, k])
    F, Ob = model.bone_frame[tree.bfs], model.bone_origin[tree.bfs]
    Fp, Op = model.bone_frame[tree.parent], model.bone_origin[tree.parent]
    FpT = jnp.swapaxes(Fp, -1, -2)
    root = tree.root
    rel_R = jnp.where(root[:, None, None], F, _mm(FpT, F))
    rel_o = jnp.where(root[:, None], Ob, _mv(FpT, Ob - Op))
    local = _mm(rel_R, L)
    rots, origins = [], []
    for lo, hi, pos in tree.levels:
        if not rots:
            rots.append(local[lo:hi])
            origins.append(rel_o[lo:hi])
            continue
        Rp, op = rots[-1], origins[-1]
        if pos is not None:
            Rp, op = Rp[pos], op[pos]
        rots.append(_mm(Rp, local[lo:hi]))
        origins.append(op + _mv(Rp, rel_o[lo:hi]))
    rot_h = jnp.concatenate(rots)[tree.back]  # hand frame (right-handed model), posed
    org_h = jnp.concatenate(origins)[tree.back]
    Rw = rotvec_to_matrix(pose[3:6])
    tw = pose[0:3]
    # Mirror then wrist: world = Rw @ M @ x_hand + tw.
    A = Rw * model.mirror[None, :]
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
    tree = _tree(model.parents, model.bone_dofs)
    # In the tree's breadth-first order: every row as carried by every bone, weighted.
    W, X = (model.weights, model.verts) if rows is None else (model.weights[rows], model.verts[rows])
    if verts is None:
        verts = blend_vertices(model, kin) if rows is None else blend_vertices(model, kin)[rows]
    v = verts
    Wb = W.T[tree.bfs]  # (B, V)
    P = jnp.einsum("bij,vj->bvi", kin.skin_rot[tree.bfs], X) + kin.skin_t[tree.bfs][:, None]
    # A DOF turns its bone's subtree: its Q and ω are the subtree's sums, taken depth by
    # depth from the tips (one add per depth, where a matrix of downstream flags over every
    # DOF and bone took a product of 31 x B per row).
    Q = _subtree_sums(tree, Wb[:, :, None] * P)  # (B, V, 3)
    om = _subtree_sums(tree, Wb)  # (B, V)
    o, a = dof_frames(model, pose, kin)
    i, ids = tree.dof_slot[:, 0], tree.dof_ids
    Ja = jnp.cross(a[ids][:, None, :], Q[i] - om[i][:, :, None] * o[ids][:, None, :])
    nv = v.shape[0]
    Jt = jnp.broadcast_to(jnp.eye(3, dtype=v.dtype)[:, None, :], (3, nv, 3))
    w = so3_left_jacobian(pose[3:6]).T  # rows: world angular velocity per unit r_k
    Jr = jnp.cross(w[:, None, :], (v - pose[0:3])[None])
    if np.array_equal(ids, np.arange(6, N_DOF)):
        return jnp.concatenate([Jt, Jr, Ja])
    return jnp.zeros((N_DOF, nv, 3), v.dtype).at[0:3].set(Jt).at[3:6].set(Jr).at[ids].set(Ja)


def _subtree_sums(tree: _Tree, x):
    """Per bone (BFS order) the sum of ``x`` (B, ...) over the bone and its descendants."""
    sums, carry = [None] * len(tree.levels), None
    for k in range(len(tree.levels) - 1, -1, -1):
        lo, hi, pos = tree.levels[k]
        s = x[lo:hi] if carry is None else x[lo:hi] + carry
        sums[k] = s
        if k:
            plo, phi, _ = tree.levels[k - 1]
            carry = s if pos is None else jnp.zeros((phi - plo,) + s.shape[1:], s.dtype).at[pos].add(s)
    return jnp.concatenate(sums)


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
    ``kin``: the pose's :func:`forward_kinematics`, when the caller has it.

    A DOF turns about its bone's local axis after the bone's earlier DOFs and before its
    later ones, so its world axis is the bone's posed rotation applied to the axis carried
    back through the later turns (a turn leaves its own axis in place)."""
    pose = jnp.asarray(pose)
    kin = forward_kinematics(model, pose) if kin is None else kin
    tree = _tree(model.parents, model.bone_dofs)
    R = _dof_turns(tree, pose)
    rot = kin.rot[tree.bfs]
    eye = np.eye(3, dtype=np.float32)
    per_slot = []
    for s in range(R.shape[1]):
        u = jnp.asarray(eye[tree.axis[:, s]])
        for k in range(R.shape[1] - 1, s, -1):
            u = jnp.einsum("bji,bj->bi", R[:, k], u)
        per_slot.append(_mv(rot, u))
    i, s = tree.dof_slot[:, 0], tree.dof_slot[:, 1]
    # Mirroring flips handedness: the turn direction about a mirrored axis is reversed, so
    # the axis that gives dv/dtheta = axis x (v - o) is det(M) * a.
    det = jnp.prod(model.mirror)
    a = jnp.stack(per_slot, 1)[i, s] * (tree.sign[i, s] * det)[:, None]
    o = kin.origin[tree.bfs[i]]
    wrist_o = jnp.broadcast_to(pose[0:3], (6, 3))
    wrist_a = jnp.asarray(np.concatenate([eye, eye]), pose.dtype)
    ids = tree.dof_ids
    if np.array_equal(ids, np.arange(6, N_DOF)):
        return jnp.concatenate([wrist_o, o]), jnp.concatenate([wrist_a, a])
    orig = jnp.zeros((N_DOF, 3), pose.dtype).at[:6].set(wrist_o).at[ids].set(o)
    axes = jnp.zeros((N_DOF, 3), pose.dtype).at[:6].set(wrist_a).at[ids].set(a)
    return orig, axes
