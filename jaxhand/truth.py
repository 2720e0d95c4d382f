"""Pose dictionaries and ``truth.json``: the pose vector as named values in file units, and
the checks of a capture's truth document.

A pose in a file is ``{DOF name: value}``: ``wrist_tx/ty/tz`` in mm, every other DOF in
degrees (``wrist_rx/ry/rz`` is the rotation vector scaled to degrees), with
``"pose_units": {"angles": "deg", "lengths": "mm"}`` beside it; in code it is a (31,)
vector in radians / mm in :data:`jaxhand.hand.DOF_NAMES` order.

``truth.json`` holds either one frame's truth (the same for every frame)::

    {"pose": {DOF name: value}, "pose_units": {"angles": "deg", "lengths": "mm"},
     "fingertips_mm": {"thumb": [x, y, z], "index": [...], ...}}

or a sequence, one entry per frame (frames without truth may be left out)::

    {"pose_units": {"angles": "deg", "lengths": "mm"},
     "frames": {"000000": {"pose": {...}, "fingertips_mm": {...}}, ...}}

An optional ``"meta"`` object is allowed at the top level and in each frame entry. The
capture folder that holds it is :mod:`jaxhand.capture`.
"""

from __future__ import annotations

import difflib
import json
import math
from typing import Mapping, Sequence

import numpy as np

from .errors import CaptureError
from .files import check_keys, finite_number, finite_vector
from .hand.skeleton import DOF_NAMES, TIP_NAMES

__all__ = ["pose_to_dict", "pose_from_dict", "parse_truth", "POSE_UNITS", "FINGERTIP_NAMES",
           "TRUTH_FRAME_KEYS"]

POSE_UNITS = {"angles": "deg", "lengths": "mm"}
FINGERTIP_NAMES = TIP_NAMES

_TRUTH_KEYS = ("pose", "pose_units", "fingertips_mm", "frames", "meta")
#: The keys of one frame's truth entry.
TRUTH_FRAME_KEYS = ("pose", "fingertips_mm", "meta")
_UNIT_KEYS = ("angles", "lengths")


def _check_units(units, where: str):
    if not isinstance(units, Mapping):
        raise CaptureError(f"{where}: 'pose_units' must be {POSE_UNITS}")
    check_keys(units, _UNIT_KEYS, f"{where}: pose_units", required=_UNIT_KEYS)
    if units["angles"] not in ("deg", "rad"):
        raise CaptureError(f"{where}: pose_units.angles is {units['angles']!r}; expected \"deg\" (or \"rad\")")
    if units["lengths"] != "mm":
        raise CaptureError(f"{where}: pose_units.lengths is {units['lengths']!r}; expected \"mm\"")


def _check_frame_truth(entry, where: str, *, has_units: bool, names):
    if not isinstance(entry, Mapping):
        raise CaptureError(f"{where}: must be an object with 'pose' and/or 'fingertips_mm'")
    check_keys(entry, TRUTH_FRAME_KEYS, where)
    if "pose" in entry:
        pose = entry["pose"]
        if not has_units:
            raise CaptureError(f"{where}: 'pose' given without 'pose_units' (expected {POSE_UNITS})")
        if not isinstance(pose, Mapping):
            raise CaptureError(f"{where}: 'pose' must be an object {{DOF name: value}}")
        for k, v in pose.items():
            finite_number(v, f"{where}: pose.{k}")
        if names is not None:
            _check_pose_names(pose, names, f"{where}: pose")
    if "fingertips_mm" in entry:
        tips = entry["fingertips_mm"]
        if not isinstance(tips, Mapping):
            raise CaptureError(f"{where}: 'fingertips_mm' must be an object {{finger: [x, y, z]}}")
        check_keys(tips, FINGERTIP_NAMES, f"{where}: fingertips_mm")
        for k, v in tips.items():
            finite_vector(v, 3, f"{where}: fingertips_mm.{k}")


def parse_truth(doc, where: str, frames: Sequence[str] | None, names=DOF_NAMES) -> dict:
    """Validate a truth document (either layout). ``frames``: the capture's frame names (a
    per-frame entry for an unknown frame is an error)."""
    if not isinstance(doc, Mapping):
        raise CaptureError(f"{where}: top level must be an object")
    check_keys(doc, _TRUTH_KEYS, where)
    has_units = "pose_units" in doc
    if has_units:
        _check_units(doc["pose_units"], where)
    if "frames" in doc:
        if "pose" in doc or "fingertips_mm" in doc:
            raise CaptureError(f"{where}: give either top-level 'pose'/'fingertips_mm' or 'frames', not both")
        per = doc["frames"]
        if not isinstance(per, Mapping):
            raise CaptureError(f"{where}: 'frames' must be an object {{frame name: {{'pose': ...}}}}")
        known = set(frames) if frames is not None else None
        for fr, entry in per.items():
            if known is not None and fr not in known:
                close = difflib.get_close_matches(fr, list(known), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise CaptureError(f"{where}: frames.{fr} is not a frame of the capture{hint}")
            _check_frame_truth(entry, f"{where}: frames.{fr}", has_units=has_units, names=names)
    else:
        _check_frame_truth({k: v for k, v in doc.items() if k in TRUTH_FRAME_KEYS}, where,
                           has_units=has_units, names=names)
    return json.loads(json.dumps(doc))  # a plain, private copy


# --------------------------------------------------------------------------- poses


def _is_length(name: str) -> bool:
    return name in ("wrist_tx", "wrist_ty", "wrist_tz")


def _check_pose_names(d: Mapping, names: Sequence[str], where: str):
    names = list(names)
    for k in d:
        if k not in names:
            close = difflib.get_close_matches(str(k), names, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise CaptureError(f"{where}: unknown DOF name {k!r}{hint}")
    missing = [n for n in names if n not in d]
    if missing:
        raise CaptureError(f"{where}: missing DOF value(s) {missing}")


def _resolve_names(names):
    return list(DOF_NAMES if names is None else names)


def pose_to_dict(pose, names=None) -> dict[str, float]:
    """A pose vector ``(D,)`` (radians / mm, in the order of ``names``, default
    ``jaxhand.hand.DOF_NAMES``) as ``{name: value}`` in file units: ``wrist_t*`` in mm,
    every other DOF in degrees."""
    names = _resolve_names(names)
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (len(names),):
        raise CaptureError(f"pose has shape {arr.shape}, expected ({len(names)},) for the names given")
    if not np.all(np.isfinite(arr)):
        bad = [n for n, v in zip(names, arr) if not math.isfinite(v)]
        raise CaptureError(f"pose has NaN or inf at {bad}")
    if len(set(names)) != len(names):
        raise CaptureError("pose names contain duplicates")
    return {n: float(v) if _is_length(n) else math.degrees(float(v)) for n, v in zip(names, arr)}


def pose_from_dict(d: Mapping[str, float], names=None, *, angles: str = "deg",
                   where: str = "pose") -> np.ndarray:
    """``{name: value}`` (file units: mm for ``wrist_t*``, ``angles`` = "deg" or "rad" for the
    rest) as a float64 vector ``(D,)`` in radians / mm, ordered as ``names`` (default
    ``jaxhand.hand.DOF_NAMES``). Unknown names (with a suggestion), missing names and
    non-finite values raise :class:`CaptureError`."""
    names = _resolve_names(names)
    if not isinstance(d, Mapping):
        raise CaptureError(f"{where}: expected an object {{DOF name: value}}, got {type(d).__name__}")
    if angles not in ("deg", "rad"):
        raise CaptureError(f"{where}: angles must be 'deg' or 'rad', got {angles!r}")
    _check_pose_names(d, names, where)
    out = np.empty(len(names))
    for i, n in enumerate(names):
        v = finite_number(d[n], f"{where}.{n}")
        out[i] = v if _is_length(n) or angles == "rad" else math.radians(v)
    return out

