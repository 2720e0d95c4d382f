"""Per-user hand shape: a hand profile (dimensions in mm) and the differentiable
construction of a :class:`HandModel` from it.

A profile holds a global ``scale`` (widths and thicknesses of every part, and the default
for every length), a ``palm_width`` factor (the palm's breadth on top of ``scale``) and the
length (mm) of each of the 19 bones that have one (:data:`LENGTH_BONES`: per digit the
metacarpal and the phalanges; a tip bone's length runs to the fingertip).

The model of a profile is the *template* (the default hand of that side) deformed bone by
bone: each bone ``b`` maps its rest points by ``x -> o'_b + L_b (x - o_b)`` with
``L_b = scale * F_b diag(λ_b, c_b, 1) F_b^T`` (``F_b`` its rest axes, ``λ_b`` its length
factor, ``c_b`` the palm-width factor on the palm and metacarpals, 1 elsewhere) and
``o'_b = o'_parent + L_parent (o_b - o_parent)``; a vertex blends its bones' maps with its
skinning weights. Joints stay joints, the bone axes keep their directions, and the mesh
keeps the template's topology and static fields, so a fit compiled for the default hand
serves every profile. :func:`reshape` is that map, written in JAX: calibration
(:mod:`jaxhand.fit.shape`) differentiates through it.

``HandModel.shape`` of a profile's model stays the template's :class:`HandShape` (it names
the mesh the model was deformed from); the model's own dimensions are
:func:`hand_dims`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..errors import CaptureError, ConfigError
from ..files import read_json, write_json_atomic
from .model import HandModel, build_hand
from .skeleton import FINGERS, HandShape

__all__ = ["LENGTH_BONES", "HandProfile", "ShapeParams", "reshape", "profile_hand", "hand_dims",
           "template_lengths", "load_profile", "save_profile", "profile_from_model",
           "PROFILE_FORMAT"]

#: The bones with a length, in this order everywhere (profiles, parameter vectors).
LENGTH_BONES: tuple[str, ...] = (("thumb_meta", "thumb_prox", "thumb_dist")
                                 + tuple(f"{f}_{s}" for f in FINGERS for s in ("meta", "prox", "mid", "dist")))
N_LENGTH = len(LENGTH_BONES)
assert N_LENGTH == 19

#: The ``format`` key of a profile file.
PROFILE_FORMAT = "jaxhand-hand-profile/1"
#: Length and width factors a profile may hold relative to its template (a typo guard:
#: adult hands span roughly 0.8x-1.2x of the default, children's hands less).
FACTOR_RANGE = (0.4, 2.5)

_PROFILE_KEYS = ("format", "side", "scale", "palm_width", "lengths_mm", "summary_mm", "calibration")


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


class ShapeParams(eqx.Module):
    """Shape parameters relative to a template, as logarithms (0 = the template):
    ``log_scale`` (), ``log_width`` () the palm-width factor, ``log_length`` (19,) the
    length factor of each bone in :data:`LENGTH_BONES` *on top of* the scale."""

    log_scale: jnp.ndarray
    log_width: jnp.ndarray
    log_length: jnp.ndarray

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


def reshape(template: HandModel, params: ShapeParams) -> HandModel:
    """The template deformed to the shape ``params`` (see the module docstring): new rest
    vertices, joint centres and fingertip offsets; weights, axes, limits, faces and every
    static field are the template's. Jittable and differentiable in ``params``."""
    s = jnp.exp(params.log_scale)
    fac = _bone_factors(template, params) * s  # (B, 3)
    F = template.bone_frame  # (B, 3, 3), columns = axes
    o = template.bone_origin
    L = jnp.einsum("bij,bj,bkj->bik", F, fac, F)  # F diag(fac) F^T
    new_o = []
    for b, par in enumerate(template.parents):
        if par < 0:
            new_o.append(s * o[b])
        else:
            new_o.append(new_o[par] + L[par] @ (o[b] - o[par]))
    new_o = jnp.stack(new_o)
    # Each vertex: Σ_b w_vb (o'_b + L_b (v - o_b)).
    rel = template.verts[None, :, :] - o[:, None, :]  # (B, V, 3)
    moved = new_o[:, None, :] + jnp.einsum("bij,bvj->bvi", L, rel)
    verts = jnp.einsum("vb,bvi->vi", template.weights, moved)
    tb = jnp.asarray(template.tip_bone)
    tip = template.tip_offset * fac[tb]  # the offset lives in the tip bone's frame
    return eqx.tree_at(lambda m: (m.verts, m.bone_origin, m.tip_offset), template,
                       (verts.astype(template.verts.dtype), new_o.astype(template.bone_origin.dtype),
                        tip.astype(template.tip_offset.dtype)))


# --------------------------------------------------------------------------------- profiles


@dataclasses.dataclass(frozen=True)
class HandProfile:
    """A user's hand: ``side``; ``scale`` (widths, thicknesses, default lengths);
    ``palm_width`` (factor on the palm's breadth); ``lengths_mm`` (19,) per bone in
    :data:`LENGTH_BONES` order, ``None`` for ``scale`` times the template's.
    ``calibration``: free-form notes of how it was estimated (written to the file)."""

    side: str = "right"
    scale: float = 1.0
    palm_width: float = 1.0
    lengths_mm: tuple | None = None
    calibration: Mapping | None = None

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

    def lengths(self) -> np.ndarray:
        """(19,) mm, the template's times ``scale`` where not given."""
        if self.lengths_mm is None:
            return self.scale * _default_lengths(self.side)
        return np.asarray(self.lengths_mm, np.float64)

    def params(self) -> ShapeParams:
        """The profile as :class:`ShapeParams` relative to its template."""
        lam = self.lengths() / (self.scale * _default_lengths(self.side))
        return ShapeParams(jnp.asarray(math.log(self.scale), jnp.float32),
                           jnp.asarray(math.log(self.palm_width), jnp.float32),
                           jnp.asarray(np.log(lam), jnp.float32))

    def template(self) -> HandModel:
        return build_hand(HandShape(side=self.side))

    def model(self) -> HandModel:
        """The profile's :class:`HandModel` (see :func:`profile_hand`)."""
        return profile_hand(self)

    @staticmethod
    def from_params(params: ShapeParams, side: str = "right", calibration=None) -> "HandProfile":
        s = float(np.exp(np.asarray(params.log_scale, np.float64)))
        w = float(np.exp(np.asarray(params.log_width, np.float64)))
        L = s * np.exp(np.asarray(params.log_length, np.float64)) * _default_lengths(side)
        return HandProfile(side=side, scale=s, palm_width=w, lengths_mm=tuple(float(x) for x in L),
                           calibration=calibration)


_DEFAULT_LENGTHS: dict = {}


def _default_lengths(side: str) -> np.ndarray:
    if side not in _DEFAULT_LENGTHS:
        _DEFAULT_LENGTHS[side] = template_lengths(build_hand(HandShape(side=side)))
    return _DEFAULT_LENGTHS[side]


def profile_hand(profile: HandProfile) -> HandModel:
    """The :class:`HandModel` of a profile: its side's template reshaped (same topology
    and static fields as :func:`default_hand`, so compiled fits are shared)."""
    return reshape(profile.template(), profile.params())


def hand_dims(model: HandModel) -> dict:
    """Dimensions of a model at pose 0 (mm), measured from its joints: ``lengths`` per bone
    (:data:`LENGTH_BONES`), ``digit`` per digit (thumb: CM to tip; fingers: MP to tip),
    ``palm_length`` (wrist crease to the middle MP), ``hand_length`` (wrist crease to the
    middle fingertip) and ``knuckle_span`` (index MP to little MP)."""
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
            "knuckle_span": float(np.linalg.norm(o[bi["index_prox"]] - o[bi["little_prox"]]))}


def profile_from_model(model: HandModel, scale: float | None = None, palm_width: float = 1.0) -> HandProfile:
    """A profile whose bone lengths are those of ``model`` (e.g. a simulated hand built
    from a :class:`HandShape`); ``scale`` defaults to ``model.shape.scale``."""
    s = float(model.shape.scale if scale is None else scale)
    return HandProfile(side=model.side, scale=s, palm_width=palm_width,
                       lengths_mm=tuple(float(x) for x in template_lengths(model)))


# --------------------------------------------------------------------------------- files


def save_profile(path, profile: HandProfile) -> Path:
    """Write a profile as JSON (atomically). ``summary_mm`` (the model's
    :func:`hand_dims`) is written for reading and ignored when loading."""
    dims = hand_dims(profile.model())
    doc = {"format": PROFILE_FORMAT, "side": profile.side,
           "scale": round(profile.scale, 6), "palm_width": round(profile.palm_width, 6),
           "lengths_mm": {n: round(float(x), 4) for n, x in zip(LENGTH_BONES, profile.lengths())},
           "summary_mm": {"hand_length": round(dims["hand_length"], 3), "palm_length": round(dims["palm_length"], 3),
                          "knuckle_span": round(dims["knuckle_span"], 3),
                          "digit": {k: round(v, 3) for k, v in dims["digit"].items()}}}
    if profile.calibration:
        doc["calibration"] = dict(profile.calibration)
    return write_json_atomic(path, doc)


def load_profile(path) -> HandProfile:
    """Read a profile JSON. Missing file, bad JSON, unknown keys or bones, non-finite or
    implausible values raise :class:`jaxhand.ConfigError` naming the file and the key.
    ``lengths_mm`` may list some bones only; the rest are ``scale`` times the template's."""
    p = Path(path)
    try:
        doc = read_json(p, what="hand profile")
    except CaptureError as e:
        raise ConfigError(str(e)) from None
    if not isinstance(doc, dict):
        raise ConfigError(f"hand profile {p}: expected a JSON object, got {type(doc).__name__}")
    bad = sorted(set(doc) - set(_PROFILE_KEYS))
    if bad:
        raise ConfigError(f"hand profile {p}: unknown key(s) {bad} (allowed: {', '.join(_PROFILE_KEYS)})")
    fmt = doc.get("format", PROFILE_FORMAT)
    if fmt != PROFILE_FORMAT:
        raise ConfigError(f"hand profile {p}: format {fmt!r} is not {PROFILE_FORMAT!r}")

    def number(key, default):
        v = doc.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"hand profile {p}: {key} must be a finite number, got {v!r}")
        return float(v)

    side = doc.get("side", "right")
    if side not in ("right", "left"):
        raise ConfigError(f"hand profile {p}: side must be 'right' or 'left', got {side!r}")
    scale = number("scale", 1.0)
    width = number("palm_width", 1.0)
    lengths = None
    if "lengths_mm" in doc:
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
        L = []
        for k, n in enumerate(LENGTH_BONES):
            v = ld.get(n, float(base[k]))
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"hand profile {p}: lengths_mm.{n} must be a finite number (mm), got {v!r}")
            L.append(float(v))
        lengths = tuple(L)
    calib = doc.get("calibration")
    try:
        return HandProfile(side=side, scale=scale, palm_width=width, lengths_mm=lengths,
                           calibration=calib if isinstance(calib, dict) else None)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None

