"""Procedural foreign hands: a population of hands that jaxhand's fitting mesh never was.

Each hand is drawn from a seed and differs from jaxhand's hand model in its proportions
*and* in its surface and kinematics, and it is built by code that shares nothing with
:mod:`jaxhand.hand` but the pose vector's meaning (DOF names, flexion toward the palm,
abduction toward the thumb):

* proportions: every phalanx length ×U(0.85, 1.15) around an anthropometric table of its
  own (not jaxhand's), the knuckle (MP) positions moved and their spacing scaled, palm
  width and thickness, finger thickness and cross-section aspect, the thumb's base position
  and axes;
* surface: each segment is its own closed superellipse tube (a squarer or rounder cross
  section than jaxhand's ellipses), fingertips capped by a superellipsoid of a drawn
  exponent, a sphere at every joint (knuckle bulges), a rounded-slab palm with thenar and
  hypothenar pads; the parts are rigid (no linear-blend skinning);
* kinematics: every flexion axis tilted by a few degrees, the thumb's rest spread, tilt and
  roll drawn.

Masks come from jaxhand's exact rasteriser applied to this mesh (the union of the closed
parts), colour frames from its shaded painter; the robot hands of
:mod:`robot_hands` are the ones with an independent renderer too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DIGITS = ("thumb", "index", "middle", "ring", "little")
FINGERS = DIGITS[1:]

#: Base proportions (mm) of this generator: phalanx lengths after Buchholz, Armstrong &
#: Goldstein (1992) segment ratios for a 190 mm hand; knuckle positions of its own.
_BASE_LEN = {"index": (44.0, 26.0, 20.0), "middle": (48.0, 30.0, 21.0), "ring": (45.0, 29.0, 21.0),
             "little": (36.0, 21.0, 19.0), "thumb": (45.0, 33.0, 25.0)}
_BASE_MP = {"index": (91.0, 24.0), "middle": (94.0, 6.0), "ring": (89.0, -11.0), "little": (81.0, -26.0)}
_BASE_RADIUS = {"index": 8.8, "middle": 9.0, "ring": 8.4, "little": 7.4, "thumb": 10.0}


def _rot(axis, angle) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@dataclass(frozen=True)
class ForeignShape:
    """The drawn parameters of one procedural hand (mm, radians; right-hand frame: ``x``
    distal, ``y`` toward the thumb, ``z`` dorsal; a left hand is its mirror image)."""

    seed: int
    side: str
    lengths: dict  # digit -> (3,) segment lengths
    mp: dict  # finger -> (3,) MP joint centre
    cm: dict  # finger -> (3,) metacarpal base
    radius: dict  # digit -> proximal half-width
    aspect: float  # finger half-height / half-width
    cross_exp: float  # superellipse exponent of the cross-sections (2 = ellipse)
    tip_exp: float  # exponent of the fingertip caps
    taper: float  # half-width lost from base to tip (fraction)
    bulge: float  # joint sphere radius / local half-width
    palm_width: float  # at the knuckles, total
    palm_wrist: float  # at the wrist, total
    palm_thick: float
    thumb_cm: np.ndarray
    thumb_spread: float
    thumb_tilt: float
    thumb_roll: float
    tilt: dict = field(default_factory=dict)  # joint -> (3,) axis perturbation

    def hand_length(self) -> float:
        """Wrist (x = 0) to the middle fingertip at the flat pose (mm)."""
        return float(self.mp["middle"][0] + sum(self.lengths["middle"]))


def sample_shape(seed: int, side: str = "right") -> ForeignShape:
    """One procedural hand's parameters, drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    scale = u(0.9, 1.1)
    spacing = u(0.85, 1.2)
    lengths = {d: tuple(scale * L * u(0.85, 1.15) for L in _BASE_LEN[d]) for d in DIGITS}
    mp, cm = {}, {}
    for f in FINGERS:
        x, y = _BASE_MP[f]
        mp[f] = np.array([scale * (x + u(-6, 6)), scale * spacing * y + u(-2, 2), u(-2, 2)])
        cm[f] = np.array([scale * u(8, 16), 0.75 * mp[f][1], 0.0])
    thick = u(0.8, 1.2)
    radius = {d: scale * thick * _BASE_RADIUS[d] * u(0.9, 1.1) for d in DIGITS}
    span = mp["index"][1] - mp["little"][1] + radius["index"] + radius["little"]
    tilt = {f"{d}_{j}": rng.normal(0, math.radians(3.0), 3) for d in DIGITS for j in ("cm", "mp", "pip", "dip")}
    return ForeignShape(
        seed=seed, side=side, lengths=lengths, mp=mp, cm=cm, radius=radius, aspect=u(0.75, 1.05),
        cross_exp=u(2.0, 3.2), tip_exp=u(1.8, 3.0), taper=u(0.12, 0.3), bulge=u(0.95, 1.15),
        palm_width=span + u(0, 6), palm_wrist=scale * u(50, 64), palm_thick=scale * u(22, 32),
        thumb_cm=np.array([scale * u(18, 28), scale * u(16, 24), scale * u(-12, -4)]),
        thumb_spread=math.radians(u(25, 45)), thumb_tilt=math.radians(u(5, 20)),
        thumb_roll=math.radians(u(55, 85)), tilt=tilt)


# --------------------------------------------------------------------------- surface parts


def _superellipse_ring(a, b, e, K):
    """(K, 2) points of |y/a|^e + |z/b|^e = 1, counter-clockwise seen from +x."""
    phi = 2 * math.pi * np.arange(K) / K
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([a * np.sign(c) * np.abs(c) ** (2 / e), b * np.sign(s) * np.abs(s) ** (2 / e)], -1)


def _closed_tube(x, a, b, e, K=14):
    """A closed tube along +x (local frame): rings at ``x`` (n,) with half-widths ``a``
    and half-heights ``b`` (n,), closed by an apex at each end. Returns (verts, faces),
    faces outward (counter-clockwise seen from outside)."""
    rings = [np.column_stack([np.full(K, xi), _superellipse_ring(ai, bi, e, K)]) for xi, ai, bi in zip(x, a, b)]
    V = np.concatenate(rings + [np.array([[x[0] - 1e-3, 0, 0], [x[-1] + 1e-3, 0, 0]])])
    n = len(x)
    idx = np.arange(n * K).reshape(n, K)
    F = []
    for i in range(n - 1):
        p, q = idx[i], idx[i + 1]
        F += [np.stack([p, np.roll(p, -1), np.roll(q, -1)], 1), np.stack([p, np.roll(q, -1), q], 1)]
    s0, s1 = n * K, n * K + 1
    F += [np.stack([np.full(K, s0), np.roll(idx[0], -1), idx[0]], 1),
          np.stack([np.full(K, s1), idx[-1], np.roll(idx[-1], -1)], 1)]
    return V, _outward(V, np.concatenate(F))


def _outward(V, F):
    """Faces with a positive signed volume (outward normals for a closed part)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum()
    return F if vol > 0 else F[:, ::-1].copy()


def _ellipsoid(r, n_lat=8, n_lon=14):
    """A closed ellipsoid with semi-axes ``r`` (3,) centred at 0."""
    th = np.linspace(0, math.pi, n_lat + 1)[1:-1]
    x = -np.cos(th) * r[0]
    s = np.sin(th)
    return _closed_tube(x, s * r[1], s * r[2], 2.0, n_lon)


def _segment(length, r0, r1, aspect, e, cap0, cap1, tip_exp, K=14):
    """A phalanx (or metacarpal) from x = 0 to ``length``: half-width ``r0`` -> ``r1``,
    a short rounded start (the joint sphere covers it) and a superellipsoid end cap of
    length ``cap1`` and exponent ``tip_exp``."""
    body = np.linspace(0.0, length - cap1, max(3, int(length / 5.0)))
    t = np.linspace(0, 1, 5)[1:]
    start = -cap0 * t[::-1]
    end = length - cap1 + cap1 * t
    x = np.concatenate([start, body, end])
    w = np.interp(x, [0.0, length], [r0, r1])
    f0 = np.where(x < 0, (1 - (np.abs(x) / cap0) ** 2).clip(0, 1) ** 0.5, 1.0)
    d1 = ((x - (length - cap1)) / cap1).clip(0, 1)
    f1 = (1 - d1 ** tip_exp).clip(0, 1) ** (1 / tip_exp)
    f = np.maximum(np.minimum(f0, f1), 0.08)
    return _closed_tube(x, w * f, aspect * w * f, e, K)


# --------------------------------------------------------------------------- the hand


class ProceduralHand:
    """A procedural hand posed by jaxhand pose vectors.

    ``shape``: a :class:`ForeignShape`. :meth:`pose_mesh` gives the posed surface
    (verts (V, 3) world mm, faces), :meth:`fingertips` the five tips (5, 3) world mm in
    thumb..little order."""

    def __init__(self, shape: ForeignShape):
        self.shape = shape
        self.mirror = np.diag([1.0, -1.0, 1.0]) if shape.side == "left" else np.eye(3)
        self._parts = self._build_parts()

    # Each part: (bone name, local verts, faces); bone frames come from _frames().
    def _build_parts(self):
        s = self.shape
        parts = []
        for f in FINGERS:
            r = s.radius[f]
            L = s.lengths[f]
            meta = np.linalg.norm(s.mp[f] - s.cm[f])
            parts.append((f"{f}_meta", *_segment(meta, 0.9 * r, r, s.aspect, s.cross_exp, 2.0, 4.0, 2.0)))
            radii = [r * (1 - s.taper * k / 3) for k in range(4)]
            for k, seg in enumerate(("prox", "mid", "dist")):
                cap1 = (0.9 if seg == "dist" else 0.4) * radii[k + 1]
                parts.append((f"{f}_{seg}", *_segment(L[k], radii[k], radii[k + 1], s.aspect, s.cross_exp,
                                                      0.5 * radii[k], cap1, s.tip_exp if seg == "dist" else 2.0)))
                V, F = _ellipsoid(np.full(3, s.bulge * radii[k]) * np.array([1.0, 1.0, s.aspect]))
                parts.append((f"{f}_{seg}", V, F))  # the joint at this segment's base
        r = s.radius["thumb"]
        radii = [r * (1 - s.taper * k / 3) for k in range(4)]
        for k, seg in enumerate(("meta", "prox", "dist")):
            cap1 = (0.9 if seg == "dist" else 0.4) * radii[k + 1]
            parts.append((f"thumb_{seg}", *_segment(s.lengths["thumb"][k], radii[k], radii[k + 1], 0.9, s.cross_exp,
                                                    0.5 * radii[k], cap1, s.tip_exp if seg == "dist" else 2.0)))
            if k:
                V, F = _ellipsoid(np.full(3, s.bulge * radii[k]))
                parts.append((f"thumb_{seg}", V, F))
        parts.append(("palm", *self._palm()))
        V, F = _ellipsoid(np.array([0.8 * s.lengths["thumb"][0], 0.45 * s.palm_wrist, 0.3 * s.palm_thick]))
        parts.append(("palm_thenar", V, F))
        V, F = _ellipsoid(np.array([0.35 * s.mp["little"][0], 0.22 * s.palm_width, 0.32 * s.palm_thick]))
        parts.append(("palm_hypothenar", V, F))
        return parts

    def _palm(self):
        """A rounded slab from the wrist (x = 0) to just past the knuckle line."""
        s = self.shape
        x_end = float(np.mean([s.mp[f][0] for f in FINGERS]))
        x = np.linspace(-6.0, x_end + 2.0, 12)
        w = 0.5 * np.interp(x, [0, x_end], [s.palm_wrist, s.palm_width])
        t = 0.5 * s.palm_thick * np.interp(x, [0, x_end], [1.0, 0.8])
        fade = np.clip(1 - ((x - x_end + 2.0) / 10.0).clip(0, 1) ** 2, 0.3, 1) * np.clip(1 - ((-x) / 8.0) ** 2, 0.3, 1)
        V, F = _closed_tube(x, w * fade, t * fade, 3.0, 24)
        V[:, 1] += 0.5 * (s.mp["index"][1] + s.mp["little"][1]) * np.clip(V[:, 0] / x_end, 0, 1)
        return V, F

    def _frames(self, pose) -> dict:
        """Bone name -> (R (3, 3), origin (3,)) in the (unmirrored) hand frame."""
        from jaxhand.hand import DOF_INDEX

        s = self.shape
        P = lambda n: float(pose[DOF_INDEX[n]])  # noqa: E731
        ax = lambda base, key: base + s.tilt[key]  # noqa: E731
        out = {"palm": (np.eye(3), np.zeros(3))}
        thenar_at = np.array([0.42 * s.lengths["thumb"][0] + s.thumb_cm[0], s.thumb_cm[1] * 0.7, -0.15 * s.palm_thick])
        out["palm_thenar"] = (_rot([0, 0, 1], s.thumb_spread), thenar_at)
        out["palm_hypothenar"] = (np.eye(3), np.array([0.55 * s.mp["little"][0], s.mp["little"][1] - 0.1 * s.palm_width,
                                                       -0.1 * s.palm_thick]))
        for f in FINGERS:
            d = s.mp[f] - s.cm[f]
            x = d / np.linalg.norm(d)
            y = np.cross([0, 0, 1.0], x)
            y /= np.linalg.norm(y)
            R = np.stack([x, y, np.cross(x, y)], 1) @ _rot(ax(np.array([0, 1.0, 0]), f"{f}_cm"), P(f"{f}_cm_flex"))
            out[f"{f}_meta"] = (R, s.cm[f])
            o = s.cm[f] + R @ np.array([np.linalg.norm(d), 0, 0])
            R = R @ _rot([0, 0, 1.0], P(f"{f}_mp_abd"))
            R = R @ _rot(ax(np.array([0, 1.0, 0]), f"{f}_mp"), P(f"{f}_mp_flex"))
            for k, (seg, joint) in enumerate((("prox", None), ("mid", "pip"), ("dist", "dip"))):
                if joint:
                    o = o + R @ np.array([s.lengths[f][k - 1], 0, 0])
                    R = R @ _rot(ax(np.array([0, 1.0, 0]), f"{f}_{joint}"), P(f"{f}_{joint}_flex"))
                out[f"{f}_{seg}"] = (R.copy(), o.copy())
        # Thumb: the metacarpal starts at the CM joint, spread from the distal axis in the palm
        # plane, tilted palmward and rolled (pronated).
        F0 = _rot([0, 0, 1], s.thumb_spread) @ _rot([0, 1, 0], s.thumb_tilt)
        R = F0 @ _rot(ax(np.array([0, 0, -1.0]), "thumb_cm"), P("thumb_cm_flex")) @ _rot([0, 1.0, 0], P("thumb_cm_abd"))
        R = R @ _rot([1.0, 0, 0], -s.thumb_roll)
        o = s.thumb_cm.copy()
        out["thumb_meta"] = (R.copy(), o.copy())
        o = o + R @ np.array([s.lengths["thumb"][0], 0, 0])
        R = R @ _rot([0, 0, 1.0], P("thumb_mp_abd")) @ _rot(ax(np.array([0, 1.0, 0]), "thumb_mp"), P("thumb_mp_flex"))
        out["thumb_prox"] = (R.copy(), o.copy())
        o = o + R @ np.array([s.lengths["thumb"][1], 0, 0])
        R = R @ _rot(ax(np.array([0, 1.0, 0]), "thumb_pip"), P("thumb_ip_flex"))
        out["thumb_dist"] = (R.copy(), o.copy())
        return out

    def _world(self, pose):
        from jaxhand.geometry import rotvecs_to_matrices_np

        pose = np.asarray(pose, np.float64)
        A = rotvecs_to_matrices_np(pose[3:6]) @ self.mirror
        return A, pose[0:3]

    def pose_mesh(self, pose):
        """The posed surface: (verts (V, 3) world mm, faces (F, 3)), outward for either side."""
        frames = self._frames(pose)
        A, t = self._world(pose)
        V, F, n = [], [], 0
        for bone, v, f in self._parts:
            R, o = frames[bone]
            V.append((v @ R.T + o) @ A.T + t)
            F.append(f + n)
            n += len(v)
        F = np.concatenate(F)
        if self.shape.side == "left":
            F = F[:, ::-1].copy()  # a reflection turns the winding
        return np.concatenate(V), F

    def fingertips(self, pose) -> np.ndarray:
        """(5, 3) world mm: the end of each distal segment on its axis (thumb..little)."""
        frames = self._frames(pose)
        A, t = self._world(pose)
        tips = []
        for d in DIGITS:
            R, o = frames[f"{d}_dist"]
            tips.append((o + R @ np.array([self.shape.lengths[d][2], 0, 0])) @ A.T + t)
        return np.stack(tips)

    def masks(self, pose, cameras) -> np.ndarray:
        from jaxhand.render import render_mesh_silhouettes

        return render_mesh_silhouettes(*self.pose_mesh(pose), cameras)

    def color(self, pose, cameras, seed: int = 0) -> np.ndarray:
        from jaxhand.render import render_mesh_color

        return render_mesh_color(*self.pose_mesh(pose), cameras, seed=seed)

    def true_lengths(self) -> dict:
        """Digit lengths (mm) of this hand: fingers MP to tip, the thumb CM to tip."""
        return {d: float(sum(self.shape.lengths[d])) for d in DIGITS}
