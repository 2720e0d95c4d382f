"""A forearm stub: a tapered elliptic tube behind the wrist, rigid with the hand base.

Real silhouettes hold part of the forearm, entering the image from a border. The
simulator renders this tube with the hand (``forearm=True``) to make such captures, and
the fitter's coverage term uses its vertices as extra candidates: a silhouette contour
sample on the forearm's outline is then explained by the stub (which moves only with the
wrist) instead of pulling the palm or the thumb toward it. The stub takes no part in the
outside penalty, so a forearm the workspace or the image cuts off costs nothing.

Hand frame (see :mod:`jaxhand.hand.skeleton`): ``x`` distal, so the tube runs along
``-x`` from just inside the palm. Sizes scale with ``HandShape.scale``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..geometry import rotvec_to_matrix

__all__ = ["forearm_mesh", "forearm_points", "posed_forearm"]

#: Semi-axes (mm) at the wrist crease and at the far end, radial (y) and dorsal (z).
_WRIST_AXES = (26.0, 12.0)
_FAR_AXES = (34.0, 22.0)
#: Dorsal offset of the tube's centre line (mm): the palm's mid-thickness at the wrist.
_Z_CENTRE = 1.0


def forearm_mesh(scale: float = 1.0, length: float = 260.0, *, n_ring: int = 24, n_len: int = 14):
    """``(verts (n_len * n_ring + 2, 3), faces)`` of the closed tube in the right-hand
    frame (mm), from ``x = 4`` (inside the palm) to ``x = -length``, faces wound outward."""
    if length <= 0:
        raise ValueError(f"forearm length must be > 0, got {length}")
    xs = np.linspace(4.0, -length, n_len) * scale
    t = (4.0 * scale - xs) / (xs[0] - xs[-1])
    ay = (_WRIST_AXES[0] + t * (_FAR_AXES[0] - _WRIST_AXES[0])) * scale
    az = (_WRIST_AXES[1] + t * (_FAR_AXES[1] - _WRIST_AXES[1])) * scale
    ang = np.linspace(0.0, 2.0 * math.pi, n_ring, endpoint=False)
    V = np.stack([np.repeat(xs, n_ring),
                  (ay[:, None] * np.cos(ang)[None]).ravel(),
                  (_Z_CENTRE * scale + az[:, None] * np.sin(ang)[None]).ravel()], 1)
    F = []
    for i in range(n_len - 1):
        for j in range(n_ring):
            a, b = i * n_ring + j, i * n_ring + (j + 1) % n_ring
            c, d = a + n_ring, b + n_ring
            F += [(a, c, b), (b, c, d)]
    cap0, cap1 = len(V), len(V) + 1
    V = np.concatenate([V, [[xs[0], 0.0, _Z_CENTRE * scale], [xs[-1], 0.0, _Z_CENTRE * scale]]])
    for j in range(n_ring):
        a, b = j, (j + 1) % n_ring
        F.append((cap0, a, b))
        o = (n_len - 1) * n_ring
        F.append((cap1, o + b, o + a))
    F = np.asarray(F, np.int64)
    # Outward winding (positive signed volume), whatever the ring orientation above.
    tri = V[F]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if vol < 0:
        F = F[:, ::-1]
    return V.astype(np.float32), np.ascontiguousarray(F)


def forearm_points(scale: float = 1.0, length: float = 260.0) -> np.ndarray:
    """The stub's vertices (hand frame, mm) that the fitter uses as coverage candidates:
    16 per ring, every 10 mm, so that a contour sample on the forearm's outline lies near
    one (with 12 every 20 mm, forearm samples near the palm went to palm vertices: the
    paper's pose with a forearm fitted the index MP 3.5 deg off, 2.7 with this stub, 0.9
    without a forearm; level 8, 224 samples per view)."""
    n_len = max(2, int(round(length / 10.0)) + 1)
    return forearm_mesh(scale, length, n_ring=16, n_len=n_len)[0][:-2]


def posed_forearm(model, pose, pts):
    """World positions (P, 3) of hand-frame points ``pts`` carried by the wrist of
    ``pose`` (and the model's mirror for a left hand); jittable."""
    pose = jnp.asarray(pose)
    R = rotvec_to_matrix(pose[3:6]) @ jnp.diag(model.mirror)
    return jnp.asarray(pts) @ R.T + pose[0:3]
