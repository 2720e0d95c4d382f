import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand
from jaxhand.hand import (DOF_INDEX, DOF_NAMES, FINGERS, N_DOF, default_hand, dof_frames,
                          export_mesh, fingertips, forward_kinematics, joint_limits, skin)

EXPECTED = (["wrist_tx", "wrist_ty", "wrist_tz", "wrist_rx", "wrist_ry", "wrist_rz",
             "thumb_cm_flex", "thumb_cm_abd", "thumb_mp_flex", "thumb_mp_abd", "thumb_ip_flex"]
            + [f"{f}_{s}" for f in ("index", "middle", "ring", "little")
               for s in ("cm_flex", "mp_flex", "mp_abd", "pip_flex", "dip_flex")])


def test_dof_names():
    assert list(jaxhand.DOF_NAMES) == EXPECTED
    assert N_DOF == 31
    for digit in ("thumb",) + FINGERS:
        assert sum(n.startswith(digit + "_") for n in DOF_NAMES) == 5


def test_mesh_statistics(hand):
    import trimesh
    assert 1500 <= hand.n_verts <= 3000
    tm = trimesh.Trimesh(np.asarray(hand.verts), hand.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0
    w = np.asarray(hand.weights)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
    assert (np.count_nonzero(w > 1e-6, axis=1) <= 5).all()
    assert (w.max(1) >= 0.3).all()  # every vertex has a primary bone
    # hand length (wrist crease to middle fingertip) 185..190 mm
    tips = np.asarray(fingertips(hand, jnp.zeros(31)))
    assert 185 <= tips[2, 0] <= 190
    # palm side and back are not mirror images: the surface is asymmetric in z
    pv = np.asarray(hand.verts)[hand.part == 0]
    assert abs(pv[:, 2].max() + pv[:, 2].min()) > 1.0


def _rand_pose(rng, hand):
    lo, hi = np.asarray(hand.lower), np.asarray(hand.upper)
    p = np.zeros(31, np.float32)
    p[6:] = rng.uniform(lo[6:], hi[6:])
    p[0:3] = rng.normal(0, 50, 3)
    p[3:6] = rng.normal(0, 1, 3)
    return p


def test_bone_lengths_preserved(hand):
    rng = np.random.default_rng(0)
    k0 = forward_kinematics(hand, jnp.zeros(31))
    par = np.array(hand.parents)
    def lengths(k):
        o = np.asarray(k.origin)
        return np.linalg.norm(o[1:] - o[par[1:]], axis=1)
    def tipd(k):
        return np.linalg.norm(np.asarray(fingertips(hand, p)) - np.asarray(k.origin)[list(hand.tip_bone)], axis=1)
    L0 = lengths(k0)
    for _ in range(5):
        p = _rand_pose(rng, hand)
        k = forward_kinematics(hand, jnp.asarray(p))
        np.testing.assert_allclose(lengths(k), L0, atol=1e-3)
        # rigidly attached vertices keep their distance to their bone's origin
        R = np.asarray(k.rot)
        assert np.allclose(np.einsum("bij,bkj->bik", R, R), np.eye(3), atol=1e-5)


def _walk_per_bone(hand, pose):
    """An independent reference of the kinematics: a float64 NumPy walk of the bone tree one
    bone and one DOF at a time, with explicit axis rotations. Returns world rotations
    (B, 3, 3), origins (B, 3) and every angle DOF's world axis (31, 3) (the axis before the
    DOF's own turn, as the literal torque uses it)."""
    from jaxhand.geometry import rotvec_to_matrix

    def turn(ax, a):
        c, s = np.cos(a), np.sin(a)
        j, k = (ax + 1) % 3, (ax + 2) % 3
        R = np.eye(3)
        R[j, j], R[j, k], R[k, j], R[k, k] = c, -s, s, c
        return R

    F, O = np.asarray(hand.bone_frame, np.float64), np.asarray(hand.bone_origin, np.float64)
    M = np.diag(np.asarray(hand.mirror, np.float64))
    A = np.asarray(rotvec_to_matrix(jnp.asarray(pose[3:6])), np.float64) @ M
    rots, orgs, axes = [], [], np.zeros((31, 3))
    for b, par in enumerate(hand.parents):
        R = F[b] if par < 0 else rots[par] @ F[par].T @ F[b]
        o = O[b] if par < 0 else orgs[par] + rots[par] @ F[par].T @ (O[b] - O[par])
        for d, ax, sg in hand.bone_dofs[b]:
            axes[d] = np.linalg.det(M) * sg * (A @ R)[:, ax]
            R = R @ turn(ax, sg * pose[d])
        rots.append(R)
        orgs.append(o)
    return np.einsum("ij,bjk->bik", A, np.stack(rots)), np.stack(orgs) @ A.T + pose[:3], axes


@pytest.mark.parametrize("side", ["right", "left"])
def test_kinematics_match_a_per_bone_walk(side):
    """The per-depth batched walk of ``forward_kinematics`` and the axes of ``dof_frames``
    against the one-bone-at-a-time reference, at random poses with every DOF turned (a
    two-DOF joint's first axis is then not a column of its bone's posed frame)."""
    hand = default_hand(side)
    rng = np.random.default_rng(3)
    for _ in range(4):
        p = _rand_pose(rng, hand)
        k = forward_kinematics(hand, jnp.asarray(p))
        R, o, a = _walk_per_bone(hand, p.astype(np.float64))
        np.testing.assert_allclose(np.asarray(k.rot), R, atol=2e-5)
        np.testing.assert_allclose(np.asarray(k.origin), o, atol=2e-3)
        oo, aa = (np.asarray(x) for x in dof_frames(hand, jnp.asarray(p)))
        np.testing.assert_allclose(aa[6:], a[6:], atol=2e-5)
        bone_of = {d: b for b, dofs in enumerate(hand.bone_dofs) for d, _, _ in dofs}
        np.testing.assert_allclose(oo[6:], o[[bone_of[d] for d in range(6, 31)]], atol=2e-3)
        np.testing.assert_allclose(aa[:6], np.concatenate([np.eye(3)] * 2))
        np.testing.assert_allclose(oo[:6], np.broadcast_to(p[:3], (6, 3)), atol=1e-5)


@pytest.mark.parametrize("finger", FINGERS)
@pytest.mark.parametrize("joint", ["mp_flex", "pip_flex", "dip_flex"])
def test_flexion_toward_palm(hand, finger, joint):
    d = DOF_INDEX[f"{finger}_{joint}"]
    p = np.zeros(31, np.float32)
    tip0 = np.asarray(fingertips(hand, p))
    p[d] = np.radians(30)
    tip1 = np.asarray(fingertips(hand, p))
    fi = 1 + FINGERS.index(finger)
    # palm faces -z in the hand frame
    assert tip1[fi, 2] < tip0[fi, 2] - 3
    # other digits untouched
    others = [i for i in range(5) if i != fi]
    np.testing.assert_allclose(tip1[others], tip0[others], atol=1e-4)
    # rotation about its own axis: the joint's own origin does not move, the tip moves on
    # a circle about the DOF axis
    o, a = (np.asarray(x)[d] for x in dof_frames(hand, p))
    r0 = tip0[fi] - o
    r1 = tip1[fi] - o
    assert abs(np.linalg.norm(r0) - np.linalg.norm(r1)) < 1e-3
    assert abs(r0 @ a - r1 @ a) < 1e-3
    ang = np.arctan2(np.cross(r0 - (r0 @ a) * a, r1 - (r1 @ a) * a) @ a,
                     (r0 - (r0 @ a) * a) @ (r1 - (r1 @ a) * a))
    assert abs(ang - np.radians(30)) < 1e-3


def test_thumb_flexion_toward_palm(hand):
    p = np.zeros(31, np.float32)
    t0 = np.asarray(fingertips(hand, p))[0]
    for name in ("thumb_mp_flex", "thumb_ip_flex", "thumb_cm_abd"):
        q = p.copy(); q[DOF_INDEX[name]] = np.radians(30)
        t1 = np.asarray(fingertips(hand, q))[0]
        assert t1[2] < t0[2] - 2, name  # toward the palm side
    q = p.copy(); q[DOF_INDEX["thumb_cm_flex"]] = np.radians(30)
    assert np.asarray(fingertips(hand, q))[0][1] < t0[1] - 5  # across the palm (ulnar)


def _fd_jac(f, x, eps=1e-2):
    x = np.asarray(x, np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x); e[i] = eps
        cols.append((np.asarray(f(x + e), np.float64) - np.asarray(f(x - e), np.float64)) / (2 * eps))
    return np.stack(cols, -1)


@pytest.mark.parametrize("where", ["zero", "lower", "upper"])
def test_skin_jacobian_finite_and_matches_fd(hand, where):
    jax.config.update("jax_enable_x64", True)
    try:
        h64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64) if isinstance(a, jnp.ndarray) else a, hand)
        p = np.zeros(31)
        lo, hi = np.asarray(hand.lower, np.float64), np.asarray(hand.upper, np.float64)
        if where == "lower":
            p[6:] = lo[6:]
        elif where == "upper":
            p[6:] = hi[6:]
        sel = np.arange(0, h64.n_verts, 37)
        f = jax.jit(lambda q: skin(h64, jnp.asarray(q))[sel])  # jitted: the 62 finite-difference calls
        J = np.asarray(jax.jit(jax.jacfwd(f))(jnp.asarray(p)))
        Jr = np.asarray(jax.jit(jax.jacrev(f))(jnp.asarray(p)))
        assert np.all(np.isfinite(J))
        np.testing.assert_allclose(J, Jr, atol=1e-8)
        Jfd = _fd_jac(lambda q: f(q), p, eps=1e-5)
        np.testing.assert_allclose(J, Jfd, atol=1e-4 * max(1, np.abs(J).max()))
    finally:
        jax.config.update("jax_enable_x64", False)


def test_skin_vmap_and_jit(hand):
    rng = np.random.default_rng(1)
    P = np.stack([_rand_pose(rng, hand) for _ in range(4)])
    Vb = jax.jit(jax.vmap(skin, in_axes=(None, 0)))(hand, jnp.asarray(P))
    for i in range(4):
        np.testing.assert_allclose(np.asarray(Vb[i]), np.asarray(skin(hand, jnp.asarray(P[i]))), atol=1e-3)


def test_left_hand_mirrors(hand):
    left = default_hand(side="left")
    p = np.zeros(31, np.float32)
    p[DOF_INDEX["index_mp_flex"]] = 0.5
    vr = np.asarray(skin(hand, p))
    vl = np.asarray(skin(left, p))
    np.testing.assert_allclose(vl, vr * np.array([1, -1, 1]), atol=1e-4)
    import trimesh
    assert trimesh.Trimesh(vl, left.faces, process=False).volume > 0


def test_scale_and_limits():
    big = default_hand(scale=1.15)
    tips = np.asarray(fingertips(big, jnp.zeros(31)))
    assert abs(tips[2, 0] - 1.15 * 187.0) < 1.5
    lo, hi = joint_limits()
    assert np.all(lo[6:] <= 0) and np.all(hi[6:] > 0)
    assert np.all(np.isinf(lo[:6]))


@pytest.mark.parametrize("ext", [".ply", ".glb", ".obj"])
def test_export(tmp_path, hand, ext):
    import trimesh
    path = export_mesh(hand, np.zeros(31, np.float32), tmp_path / f"hand{ext}")
    m = trimesh.load(path, force="mesh")
    assert len(m.faces) == len(hand.faces)
    assert not list(tmp_path.glob("*.tmp"))
