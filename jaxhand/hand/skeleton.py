"""The skeletal hand: DOF names and order, joint limits, default dimensions, bone tree.

Hand frame (right hand, pose 0): origin at the centre of the wrist crease, ``x`` distal
(toward the fingertips), ``y`` radial (toward the thumb), ``z = x × y`` dorsal (the back of
the hand). The palm faces ``-z``. Every flexion axis is the bone's local ``+y`` so that a
positive flexion turns the bone's ``+x`` toward ``-z`` (toward the palm); every abduction
axis is the bone's local ``+z``, so a positive finger abduction turns it radially (toward
the thumb). Lengths in mm, angles in radians.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..geometry import rotation_about

FINGERS = ("index", "middle", "ring", "little")
DIGITS = ("thumb",) + FINGERS
TIP_NAMES = DIGITS

WRIST_DOFS = ("wrist_tx", "wrist_ty", "wrist_tz", "wrist_rx", "wrist_ry", "wrist_rz")
THUMB_DOFS = ("thumb_cm_flex", "thumb_cm_abd", "thumb_mp_flex", "thumb_mp_abd", "thumb_ip_flex")
FINGER_DOF_SUFFIXES = ("cm_flex", "mp_flex", "mp_abd", "pip_flex", "dip_flex")

DOF_NAMES: tuple[str, ...] = (
    WRIST_DOFS + THUMB_DOFS
    + tuple(f"{f}_{s}" for f in FINGERS for s in FINGER_DOF_SUFFIXES)
)
N_DOF = len(DOF_NAMES)
DOF_INDEX = {n: i for i, n in enumerate(DOF_NAMES)}
assert N_DOF == 31

#: Indices of the DOFs that are lengths (mm); all others are angles (rad).
LENGTH_DOFS = (0, 1, 2)
#: Indices of the wrist rotation vector.
WRIST_ROT_DOFS = (3, 4, 5)
#: The 25 finger DOFs (everything but the wrist's 6).
FINGER_DOF_IDX = tuple(range(6, 31))


def is_length_dof(i: int) -> bool:
    return i in LENGTH_DOFS


# Anatomical limits in degrees (active range of motion). Sources: American Academy of
# Orthopaedic Surgeons, *Joint Motion: Method of Measuring and Recording* (1965), normal
# values for MCP/PIP/DIP/thumb; Lee & Kunii, "Model-based analysis of hand posture" (IEEE
# CG&A 1995) for abduction ranges; Cobos et al. (2008) for the small CMC flexion of the
# ring and little metacarpals (palm cupping). Extension allowances are a few degrees of
# passive hyperextension. See docs/hand_model.md for the table.
LIMITS_DEG: dict[str, tuple[float, float]] = {
    "thumb_cm_flex": (-20.0, 50.0),
    "thumb_cm_abd": (-10.0, 60.0),
    "thumb_mp_flex": (-10.0, 60.0),
    "thumb_mp_abd": (-15.0, 15.0),
    "thumb_ip_flex": (-15.0, 80.0),
    "index_cm_flex": (-2.0, 5.0),
    "middle_cm_flex": (-2.0, 5.0),
    "ring_cm_flex": (-2.0, 10.0),
    "little_cm_flex": (-2.0, 20.0),
}
for _f in FINGERS:
    LIMITS_DEG[f"{_f}_mp_flex"] = (-20.0, 90.0)
    LIMITS_DEG[f"{_f}_mp_abd"] = (-15.0, 15.0) if _f == "middle" else (-20.0, 20.0)
    LIMITS_DEG[f"{_f}_pip_flex"] = (-5.0, 110.0)
    LIMITS_DEG[f"{_f}_dip_flex"] = (-5.0, 90.0)


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)``, each (31,): radians for angles, mm for the wrist translation
    (unbounded), the wrist rotation vector unbounded."""
    lo = np.full(N_DOF, -np.inf)
    hi = np.full(N_DOF, np.inf)
    for name, (a, b) in LIMITS_DEG.items():
        i = DOF_INDEX[name]
        lo[i], hi[i] = math.radians(a), math.radians(b)
    return lo, hi


@dataclasses.dataclass(frozen=True)
class HandShape:
    """Dimensions of a hand (mm). ``scale`` multiplies everything.

    Per digit: the knuckle (MP) position in the hand frame ``(x, y)``, segment lengths
    ``(proximal, middle, distal)`` (the thumb: ``(metacarpal, proximal, distal)``), and
    width/thickness of the proximal segment (tapering toward the tip).
    Defaults: an adult right hand, 187 mm from the wrist crease to the middle fingertip.
    """

    scale: float = 1.0
    side: str = "right"
    # MP joint centres (x distal, y radial) in mm.
    mp_xy: tuple = ((88.0, 25.5), (92.0, 7.5), (88.0, -10.5), (80.0, -27.0))
    # (proximal, middle, distal) lengths per finger; distal includes the pad to the tip.
    seg_len: tuple = ((40.0, 24.0, 21.0), (45.0, 28.0, 22.0), (42.0, 27.0, 21.0), (33.0, 19.0, 19.0))
    # (width, thickness) at the proximal phalanx base.
    finger_wt: tuple = ((18.5, 17.5), (18.5, 17.0), (17.5, 16.0), (15.5, 14.0))
    cm_x: float = 12.0  # metacarpal bases (CM joints) distance from the wrist crease
    # Thumb: CM joint (x, y, z), metacarpal/proximal/distal lengths, rest spread and roll.
    thumb_cm: tuple = (22.0, 20.0, -8.0)
    thumb_len: tuple = (42.0, 31.0, 27.0)
    thumb_wt: tuple = (21.0, 19.0)
    thumb_spread_deg: float = 32.0  # angle from the distal axis in the palm plane
    thumb_roll_deg: float = 70.0  # pronation: the nail turns from dorsal toward radial
    thumb_dip_deg: float = 12.0  # the thumb leaves the palm plane slightly palmward
    palm_width_wrist: float = 58.0
    palm_thickness: float = 27.0

    def __post_init__(self):
        if self.side not in ("right", "left"):
            raise ValueError(f"HandShape.side must be 'right' or 'left', got {self.side!r}")
        if not (0.3 < self.scale < 3.0):
            raise ValueError(f"HandShape.scale must be in (0.3, 3), got {self.scale}")

    def hand_length(self) -> float:
        """Wrist crease to middle fingertip (mm)."""
        return self.scale * (self.mp_xy[1][0] + sum(self.seg_len[1]))


@dataclasses.dataclass(frozen=True)
class Bone:
    name: str
    parent: int  # -1 for the root (palm)
    origin: np.ndarray  # (3,) joint centre in the hand frame at pose 0, mm
    frame: np.ndarray  # (3, 3) columns = bone axes (x along the bone) in the hand frame
    length: float  # to the next joint (or tip)
    dofs: tuple  # ((dof index, local axis 0/1/2, sign +-1), ...) applied in order
    digit: str  # "palm", "thumb", "index", ...


def build_bones(shape: HandShape) -> list[Bone]:
    """The bone tree at pose 0, in the (right) hand frame, scaled. Order is topological."""
    s = shape.scale
    eye = np.eye(3)
    bones = [Bone("palm", -1, np.zeros(3), eye, 0.0, (), "palm")]
    # Thumb: a virtual CM bone in the palm plane (its local x along the thumb, y the
    # in-plane perpendicular, z dorsal) carries the two CM DOFs: flexion turns the thumb
    # across the palm (about -z), palmar abduction lifts it off the palm (about y). The
    # metacarpal is then pronated (rolled) so MP/IP flexion curl the thumb toward the palm.
    F = rotation_about([0, 0, 1], math.radians(shape.thumb_spread_deg)) @ rotation_about(
        [0, 1, 0], math.radians(shape.thumb_dip_deg))
    Rt = F @ rotation_about([1, 0, 0], -math.radians(shape.thumb_roll_deg))
    p = s * np.asarray(shape.thumb_cm, dtype=np.float64)
    bones.append(Bone("thumb_cm", 0, p.copy(), F, 0.0,
                      ((DOF_INDEX["thumb_cm_flex"], 2, -1.0), (DOF_INDEX["thumb_cm_abd"], 1, 1.0)), "thumb"))
    parent = len(bones) - 1
    names = ("thumb_meta", "thumb_prox", "thumb_dist")
    dofs = ((),
            ((DOF_INDEX["thumb_mp_abd"], 2, 1.0), (DOF_INDEX["thumb_mp_flex"], 1, 1.0)),
            ((DOF_INDEX["thumb_ip_flex"], 1, 1.0),))
    for nm, L, d in zip(names, shape.thumb_len, dofs):
        bones.append(Bone(nm, parent, p.copy(), Rt.copy(), s * L, d, "thumb"))
        parent = len(bones) - 1
        p = p + s * L * Rt[:, 0]
    for fi, f in enumerate(FINGERS):
        mx, my = shape.mp_xy[fi]
        cm = s * np.array([shape.cm_x, my * 0.8, 0.0])
        mp = s * np.array([mx, my, 0.0])
        ax = (mp - cm) / np.linalg.norm(mp - cm)
        # Metacarpal frame: x along the bone, z dorsal (kept orthogonal).
        z = np.array([0.0, 0.0, 1.0])
        y = np.cross(z, ax)
        y /= np.linalg.norm(y)
        Rm = np.stack([ax, y, np.cross(ax, y)], axis=1)
        bones.append(Bone(f"{f}_meta", 0, cm, Rm, float(np.linalg.norm(mp - cm)),
                          ((DOF_INDEX[f"{f}_cm_flex"], 1, 1.0),), f))
        parent = len(bones) - 1
        # Phalanges point straight distally at pose 0 (fingers together-ish).
        Rf = np.eye(3)
        p = mp.copy()
        segd = (((DOF_INDEX[f"{f}_mp_abd"], 2, 1.0), (DOF_INDEX[f"{f}_mp_flex"], 1, 1.0)),
                ((DOF_INDEX[f"{f}_pip_flex"], 1, 1.0),),
                ((DOF_INDEX[f"{f}_dip_flex"], 1, 1.0),))
        for nm, L, d in zip(("prox", "mid", "dist"), shape.seg_len[fi], segd):
            bones.append(Bone(f"{f}_{nm}", parent, p.copy(), Rf, s * L, d, f))
            parent = len(bones) - 1
            p = p + s * L * Rf[:, 0]
    return bones


def tip_bones(bones) -> list[int]:
    """Index of the last bone of each digit in ``DIGITS`` order."""
    out = []
    for d in DIGITS:
        out.append(max(i for i, b in enumerate(bones) if b.digit == d))
    return out
