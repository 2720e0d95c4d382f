"""Per-user hand shape: a hand profile (dimensions in mm) and the differentiable
construction of a :class:`HandModel` from it.

A profile holds a global ``scale`` (widths and thicknesses of every part, and the default
for every length), a ``palm_width`` factor (the palm's breadth on top of ``scale``), the
length (mm) of each of the 19 bones that have one (:data:`LENGTH_BONES`: per digit the
metacarpal and the phalanges; a tip bone's length runs to the fingertip), and where the
digits sit on the palm: per finger the knuckle (MP joint) offset in the palm plane
(``x`` distal, ``y`` radial, mm), the thumb's base (CM joint) offset (3, mm) and the
thumb's base axes (its rest spread, tilt and roll, the angles of
:class:`~jaxhand.hand.skeleton.HandShape`, as offsets). Zero offsets are the template's.

The model of a profile is the *template* (the default hand of that side) deformed bone by
bone by :func:`~jaxhand.hand.deform.reshape` (re-exported here, with
:class:`~jaxhand.hand.deform.ShapeParams`): joints stay joints, the mesh keeps the
template's topology and static fields, so a fit compiled for the default hand serves
every profile, and calibration (:mod:`jaxhand.fit.shape`) differentiates through it.

Profile files are JSON, format :data:`PROFILE_FORMAT` (version 1 files, lengths only,
still load). ``HandModel.shape`` of a profile's model stays the template's
:class:`HandShape` (it names the mesh the model was deformed from); the model's own
dimensions are :func:`hand_dims`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Mapping

import jax.numpy as jnp
import numpy as np

from ..errors import CaptureError, ConfigError
from ..files import read_json, write_json_atomic
from .deform import LENGTH_BONES, N_LENGTH, THUMB_AXES, ShapeParams, reshape, template_lengths
from .model import HandModel, build_hand
from .skeleton import FINGERS, HandShape

__all__ = ["LENGTH_BONES", "HandProfile", "ShapeParams", "reshape", "profile_hand", "hand_dims",
           "template_lengths", "load_profile", "save_profile", "profile_from_model",
           "PROFILE_FORMAT", "PROFILE_FORMATS", "THUMB_AXES", "OFFSET_RANGE_MM", "THUMB_AXES_RANGE_DEG"]

#: The ``format`` key of a profile file written now, and every format that loads.
PROFILE_FORMAT = "jaxhand-hand-profile/2"
PROFILE_FORMATS = ("jaxhand-hand-profile/1", PROFILE_FORMAT)
#: Length and width factors a profile may hold relative to its template (a typo guard:
#: adult hands span roughly 0.8x-1.2x of the default, children's hands less).
FACTOR_RANGE = (0.4, 2.5)
#: Each component of a knuckle or thumb-base offset (mm) and of the thumb's base axes
#: (deg) must lie within these (a typo guard: a finger is about 18 mm wide).
OFFSET_RANGE_MM = 30.0
THUMB_AXES_RANGE_DEG = 45.0
#: Neighbouring knuckles must stay at least this far apart across the palm (mm).
MIN_KNUCKLE_GAP_MM = 4.0

_KEYS_V1 = ("format", "side", "scale", "palm_width", "lengths_mm", "summary_mm", "calibration")
_KEYS_V2 = _KEYS_V1 + ("knuckles_mm", "thumb_base_mm", "thumb_axes_deg")


def _bone_index(model: HandModel) -> dict:
    return {n: i for i, n in enumerate(model.bone_names)}


# --------------------------------------------------------------------------------- profiles


@dataclasses.dataclass(frozen=True)
class HandProfile:
    """A user's hand: ``side``; ``scale`` (widths, thicknesses, default lengths);
    ``palm_width`` (factor on the palm's breadth); ``lengths_mm`` (19,) per bone in
    :data:`LENGTH_BONES` order, ``None`` for ``scale`` times the template's;
    ``knuckles_mm`` (4, 2) per finger (index..little) the MP joint's offset ``(x distal,
    y radial)`` mm, ``thumb_base_mm`` (3,) the thumb's CM joint offset, ``thumb_axes_deg``
    (3,) the thumb's base axes' offsets (:data:`THUMB_AXES`), each ``None`` for zeros (the
    template's). ``calibration``: free-form notes of how it was estimated (written to the
    file)."""

    side: str = "right"
    scale: float = 1.0
    palm_width: float = 1.0
    lengths_mm: tuple | None = None
    calibration: Mapping | None = None
    knuckles_mm: tuple | None = None
    thumb_base_mm: tuple | None = None
    thumb_axes_deg: tuple | None = None

    def __post_init__(self):
        where = "hand profile"
        if self.side not in ("right", "left"):
            raise ConfigError(f"{where}: side must be 'right' or 'left', got {self.side!r}")
        for k in ("scale", "palm_width"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not (FACTOR_RANGE[0] <= v <= FACTOR_RANGE[1]):
                raise ConfigError(f"{where}: {k} must be a finite number in {FACTOR_RANGE}, got {v!r}")
        if self.lengths_mm is not None:
            L = tuple(float(x) for x in self.lengths_mm)
            if len(L) != N_LENGTH:
                raise ConfigError(f"{where}: lengths_mm must hold {N_LENGTH} values ({', '.join(LENGTH_BONES)}), "
                                  f"got {len(L)}")
            object.__setattr__(self, "lengths_mm", L)
            lam = np.asarray(L) / (self.scale * _default_lengths(self.side))
            for n, x, f in zip(LENGTH_BONES, L, lam):
                if not math.isfinite(x) or not (FACTOR_RANGE[0] <= f <= FACTOR_RANGE[1]):
                    raise ConfigError(f"{where}: lengths_mm.{n} = {x!r} mm is not plausible: it must be finite and "
                                      f"{FACTOR_RANGE[0]}-{FACTOR_RANGE[1]} x scale x the template's "
                                      f"{_default_lengths(self.side)[LENGTH_BONES.index(n)]:.1f} mm")
        names = {"knuckles_mm": [f"{f}.{c}" for f in FINGERS for c in ("x", "y")],
                 "thumb_base_mm": ["x", "y", "z"], "thumb_axes_deg": list(THUMB_AXES)}
        for key, labels in names.items():
            v = getattr(self, key)
            if v is None:
                continue
            a = _checked_offsets(where, key, v, labels)
            object.__setattr__(self, key, tuple(map(tuple, a.reshape(4, 2).tolist())) if key == "knuckles_mm"
                               else tuple(a.tolist()))
        self._check_knuckle_order(where)

    def _check_knuckle_order(self, where):
        y = self.knuckle_positions()[:, 1]
        for k in range(3):
            if y[k] - y[k + 1] < MIN_KNUCKLE_GAP_MM:
                raise ConfigError(f"{where}: knuckles_mm puts the {FINGERS[k]} knuckle {y[k] - y[k + 1]:.1f} mm "
                                  f"radial of the {FINGERS[k + 1]} one (y {y[k]:.1f} and {y[k + 1]:.1f} mm); "
                                  f"neighbouring knuckles must stay at least {MIN_KNUCKLE_GAP_MM:g} mm apart")

    def lengths(self) -> np.ndarray:
        """(19,) mm, the template's times ``scale`` where not given."""
        if self.lengths_mm is None:
            return self.scale * _default_lengths(self.side)
        return np.asarray(self.lengths_mm, np.float64)

    def knuckles(self) -> np.ndarray:
        """(4, 2) mm: the knuckle offsets (zeros where not given)."""
        return np.zeros((4, 2)) if self.knuckles_mm is None else np.asarray(self.knuckles_mm, np.float64)

    def thumb_base(self) -> np.ndarray:
        """(3,) mm: the thumb base's offset."""
        return np.zeros(3) if self.thumb_base_mm is None else np.asarray(self.thumb_base_mm, np.float64)

    def thumb_axes(self) -> np.ndarray:
        """(3,) degrees: the thumb's base axes' offsets (:data:`THUMB_AXES`)."""
        return np.zeros(3) if self.thumb_axes_deg is None else np.asarray(self.thumb_axes_deg, np.float64)

    def knuckle_positions(self) -> np.ndarray:
        """(4, 3) mm: the model's MP joint centres at pose 0 in the hand frame (the same as
        :func:`profile_hand`'s, computed without building it)."""
        t = _template_joints(self.side)
        lam = self.lengths() / (self.scale * _default_lengths(self.side))
        out = []
        for k, f in enumerate(FINGERS):
            cm, mp = t[f"{f}_meta"], t[f"{f}_prox"]
            # The palm maps the CM by scale x diag(palm, width, 1); the metacarpal (along
            # its own axis) stretches by its length factor.
            cm2 = self.scale * np.array([cm[0] * t["palm_stretch"](lam), self.palm_width * cm[1], cm[2]])
            out.append(cm2 + self.scale * lam[LENGTH_BONES.index(f"{f}_meta")] * (mp - cm)
                       + np.r_[self.knuckles()[k], 0.0])
        return np.stack(out)

    def params(self) -> ShapeParams:
        """The profile as :class:`ShapeParams` relative to its template."""
        lam = self.lengths() / (self.scale * _default_lengths(self.side))
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return ShapeParams(f32(math.log(self.scale)), f32(math.log(self.palm_width)), f32(np.log(lam)),
                           f32(self.knuckles()), f32(self.thumb_base()), f32(np.radians(self.thumb_axes())))

    def template(self) -> HandModel:
        return build_hand(HandShape(side=self.side))

    def model(self) -> HandModel:
        """The profile's :class:`HandModel` (see :func:`profile_hand`)."""
        return profile_hand(self)

    @staticmethod
    def from_params(params: ShapeParams, side: str = "right", calibration=None) -> "HandProfile":
        f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
        s = float(np.exp(f64(params.log_scale)))
        w = float(np.exp(f64(params.log_width)))
        L = s * np.exp(f64(params.log_length)) * _default_lengths(side)
        return HandProfile(side=side, scale=s, palm_width=w, lengths_mm=tuple(float(x) for x in L),
                           calibration=calibration, knuckles_mm=f64(params.knuckle),
                           thumb_base_mm=f64(params.thumb_base), thumb_axes_deg=np.degrees(f64(params.thumb_axes)))


def _checked_offsets(where, key, v, labels) -> np.ndarray:
    try:
        a = np.asarray(v, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {key} must hold {len(labels)} numbers ({', '.join(labels)}), got {v!r}") from None
    if a.shape != (len(labels),):
        raise ConfigError(f"{where}: {key} must hold {len(labels)} numbers ({', '.join(labels)}), got {a.size}")
    lim = THUMB_AXES_RANGE_DEG if key == "thumb_axes_deg" else OFFSET_RANGE_MM
    unit = "deg" if key == "thumb_axes_deg" else "mm"
    for n, x in zip(labels, a):
        if not math.isfinite(x) or abs(x) > lim:
            raise ConfigError(f"{where}: {key}.{n} = {x!r} {unit} is not plausible: it must be finite and "
                              f"within ±{lim:g} {unit} of the template's")
    return a


_DEFAULT_LENGTHS: dict = {}
_TEMPLATE_JOINTS: dict = {}


def _default_lengths(side: str) -> np.ndarray:
    if side not in _DEFAULT_LENGTHS:
        _DEFAULT_LENGTHS[side] = template_lengths(build_hand(HandShape(side=side)))
    return _DEFAULT_LENGTHS[side]


def _template_joints(side: str) -> dict:
    """The template's joint centres by bone name (mm), and ``palm_stretch(λ)``: the palm's
    length factor (the metacarpals' geometric mean, as :func:`reshape`'s)."""
    if side not in _TEMPLATE_JOINTS:
        m = build_hand(HandShape(side=side))
        d = {n: np.asarray(o, np.float64) for n, o in zip(m.bone_names, np.asarray(m.bone_origin))}
        meta = [LENGTH_BONES.index(f"{f}_meta") for f in FINGERS]
        d["palm_stretch"] = lambda lam: float(np.exp(np.mean(np.log(lam[meta]))))
        _TEMPLATE_JOINTS[side] = d
    return _TEMPLATE_JOINTS[side]


def profile_hand(profile: HandProfile) -> HandModel:
    """The :class:`HandModel` of a profile: its side's template reshaped (same topology
    and static fields as :func:`default_hand`, so compiled fits are shared)."""
    return reshape(profile.template(), profile.params())


def hand_dims(model: HandModel) -> dict:
    """Dimensions of a model at pose 0 (mm), measured from its joints: ``lengths`` per bone
    (:data:`LENGTH_BONES`), ``digit`` per digit (thumb: CM to tip; fingers: MP to tip),
    ``palm_length`` (wrist crease to the middle MP), ``hand_length`` (wrist crease to the
    middle fingertip), ``knuckle_span`` (index MP to little MP), ``knuckles`` per finger
    its MP joint centre and ``thumb_cm`` the thumb's CM joint centre (hand frame, (3,)
    lists)."""
    o = np.asarray(model.bone_origin, np.float64)
    L = template_lengths(model)
    lengths = {n: float(x) for n, x in zip(LENGTH_BONES, L)}
    digit = {"thumb": lengths["thumb_meta"] + lengths["thumb_prox"] + lengths["thumb_dist"]}
    for f in FINGERS:
        digit[f] = lengths[f"{f}_prox"] + lengths[f"{f}_mid"] + lengths[f"{f}_dist"]
    bi = _bone_index(model)
    mid_mp = o[bi["middle_prox"]]
    return {"lengths": lengths, "digit": digit,
            "palm_length": float(np.linalg.norm(mid_mp - o[bi["palm"]])),
            "hand_length": float(np.linalg.norm(mid_mp - o[bi["palm"]]) + digit["middle"]),
            "knuckle_span": float(np.linalg.norm(o[bi["index_prox"]] - o[bi["little_prox"]])),
            "knuckles": {f: o[bi[f"{f}_prox"]].tolist() for f in FINGERS},
            "thumb_cm": o[bi["thumb_cm"]].tolist()}


def profile_from_model(model: HandModel, scale: float | None = None, palm_width: float = 1.0) -> HandProfile:
    """A profile whose bone lengths are those of ``model`` (e.g. a simulated hand built
    from a :class:`HandShape`); ``scale`` defaults to ``model.shape.scale``."""
    s = float(model.shape.scale if scale is None else scale)
    return HandProfile(side=model.side, scale=s, palm_width=palm_width,
                       lengths_mm=tuple(float(x) for x in template_lengths(model)))


# --------------------------------------------------------------------------------- files


def save_profile(path, profile: HandProfile) -> Path:
    """Write a profile as JSON (atomically), format :data:`PROFILE_FORMAT`:
    ``knuckles_mm`` {finger: [dx, dy]}, ``thumb_base_mm`` [dx, dy, dz], ``thumb_axes_deg``
    {spread, tilt, roll} next to version 1's keys. ``summary_mm`` (the model's
    :func:`hand_dims`) is written for reading and ignored when loading."""
    dims = hand_dims(profile.model())
    r = lambda a, n=3: [round(float(x), n) for x in a]  # noqa: E731
    doc = {"format": PROFILE_FORMAT, "side": profile.side,
           "scale": round(profile.scale, 6), "palm_width": round(profile.palm_width, 6),
           "lengths_mm": {n: round(float(x), 4) for n, x in zip(LENGTH_BONES, profile.lengths())},
           "knuckles_mm": {f: r(k, 4) for f, k in zip(FINGERS, profile.knuckles())},
           "thumb_base_mm": r(profile.thumb_base(), 4),
           "thumb_axes_deg": {n: round(float(x), 4) for n, x in zip(THUMB_AXES, profile.thumb_axes())},
           "summary_mm": {"hand_length": round(dims["hand_length"], 3), "palm_length": round(dims["palm_length"], 3),
                          "knuckle_span": round(dims["knuckle_span"], 3),
                          "digit": {k: round(v, 3) for k, v in dims["digit"].items()},
                          "knuckles": {f: r(v) for f, v in dims["knuckles"].items()},
                          "thumb_cm": r(dims["thumb_cm"])}}
    if profile.calibration:
        doc["calibration"] = dict(profile.calibration)
    return write_json_atomic(path, doc)


def _finite(p, key, v, unit=""):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"hand profile {p}: {key} must be a finite number{unit}, got {v!r}")
    return float(v)


def _read_lengths(p, doc, scale, side):
    ld = doc["lengths_mm"]
    if not isinstance(ld, dict):
        raise ConfigError(f"hand profile {p}: lengths_mm must be an object {{bone: mm}}")
    unknown = sorted(set(ld) - set(LENGTH_BONES))
    if unknown:
        raise ConfigError(f"hand profile {p}: lengths_mm has unknown bone(s) {unknown} "
                          f"(bones: {', '.join(LENGTH_BONES)})")
    if not (FACTOR_RANGE[0] <= scale <= FACTOR_RANGE[1]):
        raise ConfigError(f"hand profile {p}: scale must be in {FACTOR_RANGE}, got {scale}")
    base = scale * _default_lengths(side)
    return tuple(_finite(p, f"lengths_mm.{n}", ld.get(n, float(base[k])), " (mm)") for k, n in enumerate(LENGTH_BONES))


def _read_offsets(p, doc):
    """The version-2 keys: (knuckles (4, 2) or None, thumb base (3,) or None, thumb axes
    (3,) or None); names checked, values finite (ranges: :class:`HandProfile`'s)."""
    out = []
    for key, names, width in (("knuckles_mm", FINGERS, 2), ("thumb_axes_deg", THUMB_AXES, 1)):
        v = doc.get(key)
        if v is None:
            out.append(None)
            continue
        unit = "[dx, dy] (mm)" if width == 2 else "a number (deg)"
        if not isinstance(v, dict):
            raise ConfigError(f"hand profile {p}: {key} must be an object {{{'|'.join(names)}: {unit}}}")
        unknown = sorted(set(v) - set(names))
        if unknown:
            raise ConfigError(f"hand profile {p}: {key} has unknown name(s) {unknown} (names: {', '.join(names)})")
        rows = []
        for n in names:
            x = v.get(n, [0.0] * width if width > 1 else 0.0)
            xs = x if width > 1 else [x]
            if not isinstance(xs, list) or len(xs) != width:
                raise ConfigError(f"hand profile {p}: {key}.{n} must be {unit}, got {x!r}")
            rows.append([_finite(p, f"{key}.{n}", e) for e in xs])
        out.append(rows if width > 1 else [r[0] for r in rows])
    tb = doc.get("thumb_base_mm")
    if tb is not None:
        if not isinstance(tb, list) or len(tb) != 3:
            raise ConfigError(f"hand profile {p}: thumb_base_mm must be [dx, dy, dz] (mm), got {tb!r}")
        tb = [_finite(p, "thumb_base_mm", e) for e in tb]
    return out[0], tb, out[1]


def load_profile(path) -> HandProfile:
    """Read a profile JSON (format 1 or 2; a version-1 file has zero knuckle and thumb
    offsets). Missing file, bad JSON, unknown keys, bones or fingers, non-finite or
    implausible values raise :class:`jaxhand.ConfigError` naming the file and the key.
    ``lengths_mm`` may list some bones only (the rest are ``scale`` times the template's),
    ``knuckles_mm`` and ``thumb_axes_deg`` some names only (the rest 0)."""
    p = Path(path)
    try:
        doc = read_json(p, what="hand profile")
    except CaptureError as e:
        raise ConfigError(str(e)) from None
    if not isinstance(doc, dict):
        raise ConfigError(f"hand profile {p}: expected a JSON object, got {type(doc).__name__}")
    fmt = doc.get("format", PROFILE_FORMAT)
    if fmt not in PROFILE_FORMATS:
        raise ConfigError(f"hand profile {p}: format {fmt!r} is not one of {PROFILE_FORMATS}")
    keys = _KEYS_V1 if fmt == PROFILE_FORMATS[0] else _KEYS_V2
    bad = sorted(set(doc) - set(keys))
    if bad:
        raise ConfigError(f"hand profile {p}: unknown key(s) {bad} for format {fmt!r} (allowed: {', '.join(keys)})")
    side = doc.get("side", "right")
    if side not in ("right", "left"):
        raise ConfigError(f"hand profile {p}: side must be 'right' or 'left', got {side!r}")
    scale = _finite(p, "scale", doc.get("scale", 1.0))
    width = _finite(p, "palm_width", doc.get("palm_width", 1.0))
    lengths = _read_lengths(p, doc, scale, side) if "lengths_mm" in doc else None
    knuckles, thumb_base, thumb_axes = _read_offsets(p, doc)
    calib = doc.get("calibration")
    try:
        return HandProfile(side=side, scale=scale, palm_width=width, lengths_mm=lengths,
                           calibration=calib if isinstance(calib, dict) else None, knuckles_mm=knuckles,
                           thumb_base_mm=thumb_base, thumb_axes_deg=thumb_axes)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None
