"""The procedural hand surface: closed tubes for palm, thumb and fingers, with bone weights.

Each part is a closed (watertight) generalised cylinder: rings of points around a centre
line, quads split into triangles, each end closed by a shrinking cap. Parts overlap where
they join (a finger's base lies inside the palm); silhouettes and carving only see the
union. Every vertex has a primary bone (the paper's rigid attachment) and, within a few
mm of a joint, a linear blend with the neighbouring bone so a flexed joint does not tear.

What it does not hold: the bone tree (:mod:`jaxhand.hand.skeleton`) or skinning
(:mod:`jaxhand.hand.model`).
"""

from __future__ import annotations

import math

import numpy as np

from .skeleton import FINGERS, Bone, HandShape


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


class _Builder:
    def __init__(self, n_bones):
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.weights: list[np.ndarray] = []
        self.part: list[np.ndarray] = []
        self.n = 0
        self.nb = n_bones

    def tube(self, rings, weights, part_id, n_cap0=3, n_cap1=4, cap0_len=3.0, cap1_len=None):
        """``rings`` (R, K, 3) points, ``weights`` (R, B) per ring. Adds end caps that
        shrink toward the ring centroids along the tube's end tangents."""
        rings = np.asarray(rings, dtype=np.float64)
        R, K, _ = rings.shape
        W = np.asarray(weights, dtype=np.float64)
        cen = rings.mean(axis=1)
        all_rings = [rings[i] for i in range(R)]
        all_w = [W[i] for i in range(R)]

        def cap(end, n_cap, length):
            c = cen[end]
            tang = cen[end] - cen[end - 1 if end == R - 1 else 1]
            tang = tang / np.linalg.norm(tang)
            ring = rings[end]
            out = []
            for j in range(1, n_cap + 1):
                beta = j / (n_cap + 1) * math.pi / 2
                out.append(c + (ring - c) * math.cos(beta) + tang * length * math.sin(beta))
            apex = c + tang * length
            return out, apex

        r1, apex1 = cap(R - 1, n_cap1, cap1_len if cap1_len is not None else 0.5 * np.linalg.norm(rings[-1] - cen[-1], axis=1).mean())
        r0, apex0 = cap(0, n_cap0, cap0_len)
        seq = list(reversed(r0)) + all_rings + r1
        wseq = [W[0]] * len(r0) + all_w + [W[-1]] * len(r1)
        pts = np.concatenate([np.stack(seq).reshape(-1, 3), apex0[None], apex1[None]])
        wts = np.concatenate([np.repeat(np.stack(wseq), K, axis=0), W[:1], W[-1:]])
        nr = len(seq)
        base = self.n
        idx = base + np.arange(nr * K).reshape(nr, K)
        f = []
        for i in range(nr - 1):
            a, b = idx[i], idx[i + 1]
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            f.append(np.stack([a, b, b1], 1))
            f.append(np.stack([a, b1, a1], 1))
        i0, i1 = base + nr * K, base + nr * K + 1
        first, last = idx[0], idx[-1]
        f.append(np.stack([np.full(K, i0), first, np.roll(first, -1)], 1))
        f.append(np.stack([np.full(K, i1), np.roll(last, -1), last], 1))
        self.verts.append(pts)
        self.faces.append(np.concatenate(f))
        self.weights.append(wts)
        self.part.append(np.full(len(pts), part_id))
        self.n += len(pts)

    def result(self):
        return (np.concatenate(self.verts), np.concatenate(self.faces).astype(np.int32),
                np.concatenate(self.weights), np.concatenate(self.part))


def _ring(center, ey, ez, a, b, K, palmar_flat=1.0, phase=0.0):
    """Points of an elliptical ring, counter-clockwise seen from the tube's forward end.
    ``palmar_flat`` < 1 flattens the -z (palmar) half into a pad."""
    phi = phase + 2 * math.pi * np.arange(K) / K
    c, s = np.cos(phi), np.sin(phi)
    zs = np.where(s < 0, -np.abs(s) ** palmar_flat, s)
    return center[None] + (a * c)[:, None] * ey[None] + (b * zs)[:, None] * ez[None]


def _chain_weights(u, bounds, bone_ids, blends, nb):
    """Weights along a chain parametrised by arc length ``u``: bone ``bone_ids[k]`` owns
    ``bounds[k-1] <= u < bounds[k]``; near each bound blend over ``blends[k]`` mm."""
    w = np.zeros((len(u), nb))
    for i, uu in enumerate(u):
        k = int(np.searchsorted(bounds, uu, side="right"))
        w[i, bone_ids[k]] = 1.0
        for j, (bd, bl) in enumerate(zip(bounds, blends)):
            if abs(uu - bd) < bl / 2:
                t = _smoothstep((uu - bd) / bl + 0.5)
                w[i] = 0.0
                w[i, bone_ids[j]] = 1 - t
                w[i, bone_ids[j + 1]] = t
    return w


def build_mesh(shape: HandShape, bones: list[Bone]):
    """Returns ``(verts (V,3), faces (F,3), weights (V,B), part (V,))`` at pose 0 in the
    right-hand frame, mm. ``part``: 0 palm, 1 thumb, 2.. fingers."""
    bi = {b.name: i for i, b in enumerate(bones)}
    B = _Builder(len(bones))
    _add_palm(B, shape, bi)
    for fi, f in enumerate(FINGERS):
        _add_finger(B, shape, bones, bi, fi, f)
    _add_thumb(B, shape, bones, bi)
    return B.result()


def _palm_weights(x, xend, yy, fy, bi, nb):
    """Per-vertex weights (K, nb) of one palm ring: the palm near the wrist, the
    metacarpals toward the knuckles, shared between neighbours by the radial position."""
    Kp = len(yy)
    m = _smoothstep((x - 0.35 * xend) / (0.55 * xend))
    hat = np.zeros((Kp, 4))
    for k in range(Kp):
        yk = np.clip(yy[k], fy[3], fy[0])
        for j in range(3):
            lo, hi = fy[j + 1], fy[j]
            if lo <= yk <= hi:
                t = (yk - lo) / (hi - lo)
                hat[k, j], hat[k, j + 1] = t, 1 - t
                break
    w = np.zeros((Kp, nb))
    w[:, bi["palm"]] = 1 - m
    for j, f in enumerate(FINGERS):
        w[:, bi[f"{f}_meta"]] = m * hat[:, j]
    return w


def _add_palm(B: _Builder, shape: HandShape, bi):
    s = shape.scale
    Kp = 28
    fy = np.array([s * shape.mp_xy[i][1] for i in range(4)])
    fx = np.array([s * shape.mp_xy[i][0] for i in range(4)])
    fw = np.array([s * shape.finger_wt[i][0] for i in range(4)])
    y_rad = fy[0] + 0.5 * fw[0] + 1.0 * s  # radial edge at the knuckles
    y_uln = fy[3] - 0.5 * fw[3] - 1.0 * s
    half_t = 0.5 * s * shape.palm_thickness
    nrp = 15
    rings, wts = [], []
    for i in range(nrp):
        sf = i / (nrp - 1)
        wy0 = 0.5 * s * shape.palm_width_wrist
        a = (1 - sf) * wy0 + sf * 0.5 * (y_rad - y_uln)
        cy = (1 - sf) * 0.0 + sf * 0.5 * (y_rad + y_uln)
        b = half_t * (1.0 - 0.25 * sf ** 2)
        phi = 2 * math.pi * np.arange(Kp) / Kp
        yy = cy + a * np.sign(np.cos(phi)) * np.abs(np.cos(phi)) ** 0.6
        sn = np.sin(phi)
        # Back of the hand: a dome; palm side: a flatter pad, thicker at the thenar
        # (radial) and hypothenar (ulnar) bases.
        zz = np.where(sn >= 0, b * sn, -b * 0.85 * np.abs(sn) ** 0.55)
        # Distal edge follows the knuckle line (x of the MP joints, linear in y).
        order = np.argsort(fy)
        xend = np.interp(yy, fy[order], fx[order])
        x = 0.0 + sf * xend
        rings.append(np.stack([x, yy, zz], 1))
        wts.append(_palm_weights(x, xend, yy, fy, bi, B.nb))
    # tube() takes per-ring weights; the palm's vary along each ring.
    _tube_vertex_weights(B, np.stack(rings), np.stack(wts), 0, cap0_len=4.0 * s, cap1_len=6.0 * s)


def _add_finger(B: _Builder, shape: HandShape, bones, bi, fi: int, f: str):
    s = shape.scale
    Kf = 12
    L = [s * length for length in shape.seg_len[fi]]
    w0, t0 = s * shape.finger_wt[fi][0] / 2, s * shape.finger_wt[fi][1] / 2
    mp = bones[bi[f"{f}_prox"]].origin
    total = sum(L)
    tip_cap = 0.9 * t0 * 0.8
    u = np.concatenate([np.linspace(-1.2 * t0, 0, 3)[:-1],
                        np.arange(0.0, total - tip_cap + 1e-6, 5.2 * s)])
    if total - tip_cap - u[-1] > 1.5:
        u = np.append(u, total - tip_cap)
    taper = 1.0 - 0.22 * np.clip(u / total, 0, 1)
    rings = []
    for uu, tp in zip(u, taper):
        c = mp + np.array([uu, 0.0, 0.0])
        rings.append(_ring(c, np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), w0 * tp, t0 * tp, Kf, palmar_flat=0.8))
    bounds = np.array([0.0, L[0], L[0] + L[1]])
    ids = [bi[f"{f}_meta"], bi[f"{f}_prox"], bi[f"{f}_mid"], bi[f"{f}_dist"]]
    wts = _chain_weights(u, bounds, ids, [1.2 * t0, 1.0 * t0, 0.9 * t0], B.nb)
    B.tube(np.stack(rings), wts, 2 + fi, cap0_len=1.0, cap1_len=tip_cap / 0.8)


def _add_thumb(B: _Builder, shape: HandShape, bones, bi):
    s = shape.scale
    Kf = 12
    tb = [bones[bi[n]] for n in ("thumb_meta", "thumb_prox", "thumb_dist")]
    Rt = tb[0].frame
    cm = tb[0].origin
    L = [b.length for b in tb]
    total = sum(L)
    a0, b0 = s * shape.thumb_wt[0] / 2, s * shape.thumb_wt[1] / 2
    tip_cap = 0.8 * b0 * 0.8
    u = np.arange(-6.0 * s, total - tip_cap + 1e-6, 5.2 * s)
    if total - tip_cap - u[-1] > 1.5:
        u = np.append(u, total - tip_cap)
    rings = []
    for uu in u:
        fr = np.clip(uu / total, 0, 1)
        # Thick over the metacarpal (thenar eminence), thinner toward the tip.
        thick = 1.0 + 0.25 * math.exp(-((uu - 0.4 * L[0]) / (0.45 * L[0])) ** 2)
        tp = (1.0 - 0.25 * fr) * thick
        c = cm + uu * Rt[:, 0]
        rings.append(_ring(c, Rt[:, 1], Rt[:, 2], a0 * tp * 0.92, b0 * tp, Kf, palmar_flat=0.8))
    bounds = np.array([0.0, L[0], L[0] + L[1]])
    ids = [bi["palm"], bi["thumb_meta"], bi["thumb_prox"], bi["thumb_dist"]]
    wts = _chain_weights(u, bounds, ids, [10.0 * s, 1.0 * b0, 0.9 * b0], B.nb)
    B.tube(np.stack(rings), wts, 1, cap0_len=3.0, cap1_len=tip_cap / 0.8)


def _tube_vertex_weights(B: _Builder, rings, wv, part_id, cap0_len, cap1_len):
    """Like ``_Builder.tube`` but with per-vertex weights ``wv`` (R, K, nb)."""
    R, K, _ = rings.shape
    B.tube(rings, np.zeros((R, B.nb)), part_id, cap0_len=cap0_len, cap1_len=cap1_len)
    w = B.weights[-1]
    n_cap0 = 3
    n_cap1 = 4
    # Layout: cap0 rings, main rings, cap1 rings, apex0, apex1.
    rows = [wv[0]] * n_cap0 + [wv[i] for i in range(R)] + [wv[-1]] * n_cap1
    w[: len(rows) * K] = np.concatenate(rows)
    w[-2] = wv[0].mean(axis=0)
    w[-1] = wv[-1].mean(axis=0)
