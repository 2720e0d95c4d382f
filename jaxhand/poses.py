"""Pose sources: the default scene's hand base, the paper's named poses, a natural random
sampler and smooth sequences between key poses. Poses are (31,) vectors in
:data:`jaxhand.hand.DOF_NAMES` order (radians, mm).

What it does not hold: rendering (:mod:`jaxhand.render`), degradations and simulated
captures (:mod:`jaxhand.sim`, which re-exports these names).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .errors import JaxhandError
from .geometry import matrix_to_rotvec, rotvec_to_matrix
from .hand import DOF_INDEX, N_DOF, HandModel, default_hand

__all__ = ["base_pose", "named_pose", "POSE_NAMES", "random_poses", "sequence_poses"]

# ----------------------------------------------------------------------------------
# poses

#: The default scene's hand base: the hand points up (+Z), palm toward the front camera
#: (-Y), the wrist crease 95 mm below the workspace centre.
_BASE_R = np.stack([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]], axis=1)  # hand x->Z, y->X, z->Y
_BASE_T = np.array([0.0, 0.0, -95.0])


def base_pose() -> np.ndarray:
    """The flat hand (all finger DOFs 0) at the default scene's base, (31,) float32."""
    p = np.zeros(N_DOF, np.float32)
    p[0:3] = _BASE_T
    p[3:6] = matrix_to_rotvec(_BASE_R)
    return p


def _deg(**kw):
    p = base_pose()
    for k, v in kw.items():
        p[DOF_INDEX[k]] = math.radians(v)
    return p


_NAMED = {
    "flat": lambda: base_pose(),
    # The paper's simulator experiment: index MP flexed 10 degrees, the rest straight.
    "paper-mp10": lambda: _deg(index_mp_flex=10.0),
    "paper-mp30": lambda: _deg(index_mp_flex=30.0),
    "paper-mp45": lambda: _deg(index_mp_flex=45.0),
    "point": lambda: _deg(**{f"{f}_{j}": v for f in ("middle", "ring", "little")
                             for j, v in (("mp_flex", 80), ("pip_flex", 95), ("dip_flex", 60))},
                          thumb_cm_abd=30, thumb_mp_flex=35, thumb_ip_flex=30),
    "fist": lambda: _deg(**{f"{f}_{j}": v for f in ("index", "middle", "ring", "little")
                            for j, v in (("mp_flex", 85), ("pip_flex", 100), ("dip_flex", 65))},
                         thumb_cm_abd=35, thumb_cm_flex=25, thumb_mp_flex=40, thumb_ip_flex=40,
                         little_cm_flex=12, ring_cm_flex=6),
    "spread": lambda: _deg(index_mp_abd=15, middle_mp_abd=3, ring_mp_abd=-10, little_mp_abd=-18,
                           thumb_cm_abd=25, thumb_cm_flex=-15),
    "pinch": lambda: _deg(index_mp_flex=40, index_pip_flex=55, index_dip_flex=35,
                          thumb_cm_abd=45, thumb_cm_flex=20, thumb_mp_flex=20, thumb_ip_flex=20),
    "victory": lambda: _deg(index_mp_abd=12, middle_mp_abd=-6,
                            **{f"{f}_{j}": v for f in ("ring", "little")
                               for j, v in (("mp_flex", 80), ("pip_flex", 95), ("dip_flex", 60))},
                            thumb_cm_abd=35, thumb_cm_flex=25, thumb_mp_flex=30, thumb_ip_flex=25),
}
POSE_NAMES = tuple(_NAMED)


def named_pose(name: str) -> np.ndarray:
    """A named pose at the default base: ``flat``, ``paper-mp10`` (the paper's experiment:
    index MP flexed 10 deg), ``paper-mp30``, ``paper-mp45``, ``point``, ``fist``,
    ``spread``, ``pinch``, ``victory``."""
    if name not in _NAMED:
        raise JaxhandError(f"unknown pose {name!r}; expected one of {', '.join(POSE_NAMES)}")
    return _NAMED[name]().astype(np.float32)


def random_poses(n: int, *, seed: int = 0, spread: float = 0.5, model: HandModel | None = None,
                 base: np.ndarray | None = None, wrist_jitter_mm: float = 0.0,
                 wrist_jitter_deg: float = 0.0) -> np.ndarray:
    """``n`` natural random poses (n, 31) within the joint limits.

    Each finger draws one curl ``c ~ U(0, spread)`` that drives its MP/PIP/DIP together
    (the DIP-PIP coupling of real hands, DIP ~ 2/3 PIP), plus independent jitter of
    ``0.15 * spread`` of each range, and a small abduction; the thumb likewise. ``spread``
    in [0, 1] scales how far from the flat hand poses go.
    """
    if not (0.0 <= spread <= 1.0):
        raise JaxhandError(f"random_poses: spread must be in [0, 1], got {spread}")
    model = model or default_hand()
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(model.lower, np.float64), np.asarray(model.upper, np.float64)
    out = np.repeat((base_pose() if base is None else np.asarray(base))[None].astype(np.float64), n, 0)
    for k in range(n):
        p = out[k]
        for f in ("index", "middle", "ring", "little"):
            c = rng.uniform(0, spread)
            for j, frac in (("mp_flex", 0.9), ("pip_flex", 1.0), ("dip_flex", 0.67)):
                i = DOF_INDEX[f"{f}_{j}"]
                p[i] = c * frac * hi[i] + rng.normal(0, 0.08 * spread) * (hi[i] - lo[i])
            i = DOF_INDEX[f"{f}_mp_abd"]
            p[i] = rng.uniform(-0.6, 0.6) * spread * hi[i] * (1 - 0.7 * c)
            i = DOF_INDEX[f"{f}_cm_flex"]
            p[i] = c * hi[i]
        c = rng.uniform(0, spread)
        for j, frac in (("cm_flex", 0.5), ("cm_abd", 0.7), ("mp_flex", 0.7), ("mp_abd", 0.0), ("ip_flex", 0.6)):
            i = DOF_INDEX[f"thumb_{j}"]
            p[i] = c * frac * hi[i] + rng.normal(0, 0.08 * spread) * (hi[i] - lo[i])
        if wrist_jitter_mm > 0:
            p[0:3] += rng.normal(0, wrist_jitter_mm, 3)
        if wrist_jitter_deg > 0:
            dR = np.asarray(rotvec_to_matrix(jnp.asarray(rng.normal(0, math.radians(wrist_jitter_deg), 3))))
            R = dR @ np.asarray(rotvec_to_matrix(jnp.asarray(p[3:6])))
            p[3:6] = matrix_to_rotvec(R)
        fin = slice(6, N_DOF)
        p[fin] = np.clip(p[fin], lo[fin], hi[fin])
    return out.astype(np.float32)


def sequence_poses(n_frames: int, *, seed: int = 0, keys=("flat", "fist", "flat", "pinch", "spread"),
                   n_random: int = 2, spread: float = 0.5, wrist_mm: float = 15.0) -> np.ndarray:
    """A smooth motion (n_frames, 31): the named key poses (open -> fist -> open -> pinch
    -> spread), then ``n_random`` natural random poses, eased between (smoothstep), with
    a slow wrist drift of about ``wrist_mm``."""
    if n_frames < 2:
        raise JaxhandError(f"sequence_poses: need at least 2 frames, got {n_frames}")
    K = [named_pose(k) for k in keys] + list(random_poses(n_random, seed=seed, spread=spread))
    K = np.stack(K).astype(np.float64)
    t = np.linspace(0, len(K) - 1, n_frames)
    i = np.minimum(t.astype(int), len(K) - 2)
    f = t - i
    f = f * f * (3 - 2 * f)
    P = K[i] * (1 - f)[:, None] + K[i + 1] * f[:, None]
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 3)
    u = np.linspace(0, 2 * np.pi, n_frames)
    P[:, 0:3] += wrist_mm * np.sin(u[:, None] * 0.7 + ph[None])
    return P.astype(np.float32)
