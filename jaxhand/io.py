"""Capture folders, atomic file writes and pose dictionaries.

A *capture* is a folder (issue 2 section 4)::

    cameras.json            {"units": "mm",
                             "cameras": [{"name", "K", "dist", "R", "t", "width", "height"}, ...],
                             "workspace": {"center": [x, y, z], "size": 512}}   # workspace optional
    <camera name>/<frame>.png   one image per camera per frame, the same frame names in every
                                camera: a single-channel mask (non-zero = hand) or a colour image
                                of the hand in front of a blue board
    background/<camera>.png     optional: an empty-scene colour image per camera (background
                                difference, chroma-key estimation)
    truth.json              optional, see below

``truth.json`` holds either one frame's truth (a single image set, or the same truth for all
frames)::

    {"pose": {DOF name: value}, "pose_units": {"angles": "deg", "lengths": "mm"},
     "fingertips_mm": {"thumb": [x, y, z], "index": [...], ...}}

or a sequence, one entry per frame (frames without truth may be left out)::

    {"pose_units": {"angles": "deg", "lengths": "mm"},
     "frames": {"000000": {"pose": {...}, "fingertips_mm": {...}}, ...}}

``wrist_tx/ty/tz`` are lengths (mm); every other DOF is an angle, stored in degrees in files
(``wrist_rx/ry/rz`` is the rotation vector scaled to degrees) and used in radians in code.
An optional ``"meta"`` object is allowed at the top level and in each frame entry for free-form
notes.

In memory, images are ``uint8``: masks ``(H, W)``, colour images ``(H, W, 3)`` **RGB** (they are
BGR only on disk, as OpenCV writes them). :meth:`Capture.masks` returns masks with values
{0, 255} (255 = hand). Frame names sort naturally (``f2`` before ``f10``).

Every file is written to a temporary name in its own folder and renamed into place
(``os.replace``), so a reader never sees a half-written file; :func:`write_capture` builds the
whole folder under a temporary name and swaps it in.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import re
import shutil
import struct
import sys
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .camera import Camera, CameraError, cameras_from_dicts, cameras_to_dicts
from .errors import CaptureError

__all__ = [
    "Capture",
    "read_capture",
    "write_capture",
    "write_json_atomic",
    "write_bytes_atomic",
    "write_image_atomic",
    "read_json",
    "read_image",
    "list_images",
    "pose_to_dict",
    "pose_from_dict",
    "POSE_UNITS",
    "FINGERTIP_NAMES",
    "IMAGE_SUFFIXES",
]

POSE_UNITS = {"angles": "deg", "lengths": "mm"}
FINGERTIP_NAMES = ("thumb", "index", "middle", "ring", "little")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
BACKGROUND_DIR = "background"

_TOP_KEYS = ("units", "cameras", "workspace")
_CAM_KEYS = ("name", "K", "dist", "R", "t", "width", "height")
_WORKSPACE_KEYS = ("center", "size")
_TRUTH_KEYS = ("pose", "pose_units", "fingertips_mm", "frames", "meta")
_FRAME_TRUTH_KEYS = ("pose", "fingertips_mm", "meta")
_UNIT_KEYS = ("angles", "lengths")


# --------------------------------------------------------------------------- atomic writes


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, fsync,
    then ``os.replace``. On any failure the old file (if any) is untouched and the temporary
    file is removed. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _jsonable(obj, where: str):
    """Plain JSON types from numpy/tuples/Paths; rejects NaN/inf naming the key path."""
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise CaptureError(f"{where}: key {k!r} is not a string")
            out[k] = _jsonable(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        arr = np.asarray(obj)
        if arr.dtype.kind in "fiub" and arr.ndim > 0:
            return _jsonable(arr.tolist(), where)
        obj = arr.item() if arr.ndim == 0 else arr.tolist()
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise CaptureError(f"{where}: value is {obj}; JSON files may not hold NaN or inf")
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise CaptureError(f"{where}: cannot store a {type(obj).__name__} in JSON")


def write_json_atomic(path, obj, *, indent: int | None = 2) -> Path:
    """Serialise ``obj`` (dicts, lists, numbers, strings, numpy arrays/scalars) as strict JSON
    and write it atomically. NaN/inf are refused with :class:`CaptureError` naming the key."""
    path = Path(path)
    text = json.dumps(_jsonable(obj, path.name), indent=indent, allow_nan=False)
    return write_bytes_atomic(path, (text + "\n").encode("utf-8"))


def _encode_image(path: Path, img) -> bytes:
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.dtype != np.uint8:
        raise CaptureError(f"{path}: image must be uint8 (or bool), got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]  # RGB in memory, BGR for OpenCV
    elif img.ndim != 2:
        raise CaptureError(f"{path}: image must be (H, W) or (H, W, 3), got shape {img.shape}")
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise CaptureError(f"{path}: unsupported image suffix {path.suffix!r}; use one of {IMAGE_SUFFIXES}")
    import cv2

    ok, buf = cv2.imencode(suffix, np.ascontiguousarray(img))
    if not ok:
        raise CaptureError(f"{path}: OpenCV could not encode the image")
    return buf.tobytes()


def write_image_atomic(path, img) -> Path:
    """Write a ``uint8`` mask ``(H, W)`` or RGB image ``(H, W, 3)`` (bool masks become 0/255)
    as PNG/JPEG (by suffix) atomically."""
    path = Path(path)
    return write_bytes_atomic(path, _encode_image(path, img))


# --------------------------------------------------------------------------- reading helpers


def read_json(path, *, what: str | None = None):
    """Parse a JSON file; a syntax error becomes :class:`CaptureError` with line and column."""
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: {what or 'file'} not found")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise CaptureError(f"{path}: not UTF-8 text ({e})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CaptureError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None


def read_toml(path, *, what: str = "config") -> dict:
    """Parse a TOML file; a missing file or a syntax error becomes :class:`ConfigError`
    naming ``what`` and the path."""
    import tomllib

    from .errors import ConfigError

    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{what} {p}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{what} {p}: invalid TOML: {e}") from None


def _natural_key(s: str):
    return [(0, int(p), "") if p.isdigit() else (1, 0, p) for p in re.split(r"(\d+)", s) if p]


def list_images(folder, *, where: str | None = None) -> dict[str, Path]:
    """The images of one folder as ``{stem: path}`` in natural order. Hidden files (``.*``) are
    ignored; any other non-image file, a sub-folder or two images with the same stem is a
    :class:`CaptureError` naming it."""
    folder = Path(folder)
    where = where or str(folder)
    if not folder.is_dir():
        raise CaptureError(f"{where}: folder not found")
    found: dict[str, Path] = {}
    for p in folder.iterdir():
        if p.name.startswith("."):
            continue
        if p.is_dir():
            raise CaptureError(f"{where}: unexpected sub-folder {p.name!r}; expected only images {IMAGE_SUFFIXES}")
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise CaptureError(f"{where}: {p.name!r} is not an image; expected only files ending in {IMAGE_SUFFIXES}")
        if p.stem in found:
            raise CaptureError(f"{where}: frame {p.stem!r} appears twice ({found[p.stem].name}, {p.name})")
        found[p.stem] = p
    return {k: found[k] for k in sorted(found, key=_natural_key)}


def _image_header(path: Path) -> tuple[int, int, int]:
    """``(width, height, channels)`` from a PNG/JPEG header without decoding; channels 1 or 3.
    Raises CaptureError for a corrupt or unsupported file."""
    try:
        with open(path, "rb") as f:
            head = f.read(33)
            if head[:8] == b"\x89PNG\r\n\x1a\n":
                if head[12:16] != b"IHDR":
                    raise CaptureError(f"{path}: corrupt PNG (no IHDR)")
                w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
                if depth != 8:
                    raise CaptureError(f"{path}: {depth}-bit PNG; expected 8-bit images")
                if ctype == 0:
                    return w, h, 1
                if ctype in (2, 3):
                    return w, h, 3
                raise CaptureError(f"{path}: PNG with an alpha channel; expected a mask or an RGB image")
            if head[:2] == b"\xff\xd8":
                f.seek(2)
                while True:
                    b = f.read(1)
                    while b and b != b"\xff":
                        b = f.read(1)
                    while b == b"\xff":
                        b = f.read(1)
                    if not b:
                        break
                    marker = b[0]
                    if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                        continue
                    seg = f.read(2)
                    if len(seg) < 2:
                        break
                    (length,) = struct.unpack(">H", seg)
                    if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                        data = f.read(6)
                        _, h, w, nc = struct.unpack(">BHHB", data)
                        if nc not in (1, 3):
                            raise CaptureError(f"{path}: JPEG with {nc} channels; expected 1 or 3")
                        return w, h, nc
                    f.seek(length - 2, 1)
                raise CaptureError(f"{path}: corrupt JPEG (no frame header)")
    except (OSError, struct.error) as e:
        raise CaptureError(f"{path}: cannot read image header ({e})") from None
    raise CaptureError(f"{path}: not a PNG or JPEG file")


def read_image(path) -> np.ndarray:
    """Decode a PNG/JPEG as ``uint8``: ``(H, W)`` for single-channel files, ``(H, W, 3)`` RGB
    otherwise."""
    import cv2

    path = Path(path)
    _, _, channels = _image_header(path)
    buf = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR)
    if img is None:
        raise CaptureError(f"{path}: OpenCV could not decode the image")
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    return img


# --------------------------------------------------------------------------- validation


def _check_keys(d: Mapping, allowed: Sequence[str], where: str, *, required: Sequence[str] = ()):
    for k in d:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), allowed, n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else f"; allowed: {list(allowed)}"
            raise CaptureError(f"{where}: unknown key {k!r}{hint}")
    missing = [k for k in required if k not in d]
    if missing:
        raise CaptureError(f"{where}: missing key(s) {missing}")


def _finite_vector(value, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: expected {n} numbers, got {value!r}") from None
    if arr.shape != (n,):
        raise CaptureError(f"{where}: expected {n} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CaptureError(f"{where}: contains NaN or inf: {arr.tolist()}")
    return arr


def _finite_number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CaptureError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise CaptureError(f"{where}: value is {value}; expected a finite number")
    return float(value)


def _parse_workspace(ws, where: str) -> dict:
    if not isinstance(ws, Mapping):
        raise CaptureError(f"{where}: 'workspace' must be an object {{'center': [x, y, z], 'size': mm}}")
    _check_keys(ws, _WORKSPACE_KEYS, f"{where}: workspace", required=_WORKSPACE_KEYS)
    center = _finite_vector(ws["center"], 3, f"{where}: workspace.center")
    size = _finite_number(ws["size"], f"{where}: workspace.size")
    if size <= 0:
        raise CaptureError(f"{where}: workspace.size must be > 0 mm, got {size}")
    return {"center": center.tolist(), "size": size}


def _parse_cameras_doc(doc, where: str) -> tuple[list[Camera], dict | None]:
    if not isinstance(doc, Mapping):
        raise CaptureError(f"{where}: top level must be an object with 'units' and 'cameras'")
    _check_keys(doc, _TOP_KEYS, where, required=("units", "cameras"))
    if doc["units"] != "mm":
        raise CaptureError(f"{where}: 'units' is {doc['units']!r}; jaxhand captures use \"mm\" "
                           "(convert t and workspace to millimetres)")
    items = doc["cameras"]
    if not isinstance(items, list) or not items:
        raise CaptureError(f"{where}: 'cameras' must be a non-empty list")
    for i, d in enumerate(items):
        if not isinstance(d, Mapping):
            raise CaptureError(f"{where}: cameras[{i}] must be an object")
        name = d.get("name", f"cameras[{i}]")
        _check_keys(d, _CAM_KEYS, f"{where}: camera {name!r}")
        if "name" in d:
            nm = d["name"]
            if (not isinstance(nm, str) or not nm or nm in (".", "..", BACKGROUND_DIR)
                    or "/" in nm or "\\" in nm or nm.startswith(".")):
                raise CaptureError(f"{where}: cameras[{i}].name {nm!r} cannot be a folder name "
                                   f"(non-empty, no '/', not starting with '.', not {BACKGROUND_DIR!r})")
    try:
        cams = cameras_from_dicts(list(items), source=where)
    except CameraError as e:
        raise CaptureError(str(e)) from None
    ws = doc.get("workspace")
    return cams, (None if ws is None else _parse_workspace(ws, where))


def _lazy_dof_names():
    try:
        from .hand import DOF_NAMES  # the hand model owns the names
    except ImportError:
        return None
    return tuple(DOF_NAMES)


def _check_units(units, where: str):
    if not isinstance(units, Mapping):
        raise CaptureError(f"{where}: 'pose_units' must be {POSE_UNITS}")
    _check_keys(units, _UNIT_KEYS, f"{where}: pose_units", required=_UNIT_KEYS)
    if units["angles"] not in ("deg", "rad"):
        raise CaptureError(f"{where}: pose_units.angles is {units['angles']!r}; expected \"deg\" (or \"rad\")")
    if units["lengths"] != "mm":
        raise CaptureError(f"{where}: pose_units.lengths is {units['lengths']!r}; expected \"mm\"")


def _check_frame_truth(entry, where: str, *, has_units: bool, names):
    if not isinstance(entry, Mapping):
        raise CaptureError(f"{where}: must be an object with 'pose' and/or 'fingertips_mm'")
    _check_keys(entry, _FRAME_TRUTH_KEYS, where)
    if "pose" in entry:
        pose = entry["pose"]
        if not has_units:
            raise CaptureError(f"{where}: 'pose' given without 'pose_units' (expected {POSE_UNITS})")
        if not isinstance(pose, Mapping):
            raise CaptureError(f"{where}: 'pose' must be an object {{DOF name: value}}")
        for k, v in pose.items():
            _finite_number(v, f"{where}: pose.{k}")
        if names is not None:
            _check_pose_names(pose, names, f"{where}: pose")
    if "fingertips_mm" in entry:
        tips = entry["fingertips_mm"]
        if not isinstance(tips, Mapping):
            raise CaptureError(f"{where}: 'fingertips_mm' must be an object {{finger: [x, y, z]}}")
        _check_keys(tips, FINGERTIP_NAMES, f"{where}: fingertips_mm")
        for k, v in tips.items():
            _finite_vector(v, 3, f"{where}: fingertips_mm.{k}")


def _parse_truth(doc, where: str, frames: Sequence[str] | None, names=None) -> dict:
    """Validate a truth document (either layout). ``frames``: the capture's frame names (a
    per-frame entry for an unknown frame is an error)."""
    if not isinstance(doc, Mapping):
        raise CaptureError(f"{where}: top level must be an object")
    _check_keys(doc, _TRUTH_KEYS, where)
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
        _check_frame_truth({k: v for k, v in doc.items() if k in _FRAME_TRUTH_KEYS}, where,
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
    if names is None:
        names = _lazy_dof_names()
        if names is None:
            raise CaptureError("pose names not given and jaxhand.hand.DOF_NAMES is unavailable")
    return list(names)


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
        v = _finite_number(d[n], f"{where}.{n}")
        out[i] = v if _is_length(n) or angles == "rad" else math.radians(v)
    return out


# --------------------------------------------------------------------------- the capture


@dataclasses.dataclass(frozen=True, eq=False)
class Capture:
    """A capture folder, validated by :func:`read_capture`; images are decoded on demand.

    ``cameras``: list of :class:`~jaxhand.camera.Camera` in ``cameras.json`` order;
    ``frames``: frame names in natural order; ``workspace``: ``{"center": [x, y, z] mm,
    "size": mm}`` or None; ``truth``: the parsed ``truth.json`` or None; ``is_color``: True
    when the images are colour (masks are then extracted by :mod:`jaxhand.silhouette`).
    """

    path: Path
    cameras: list
    frames: list
    workspace: dict | None
    truth: dict | None
    is_color: bool
    files: dict = dataclasses.field(repr=False)  # (camera name, frame) -> Path
    background_files: dict = dataclasses.field(repr=False, default_factory=dict)  # camera -> Path

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def has_background(self) -> bool:
        return len(self.background_files) == len(self.cameras)

    def __len__(self) -> int:
        return len(self.frames)

    def _check_frame(self, frame: str):
        if frame not in self.frames:
            close = difflib.get_close_matches(str(frame), self.frames, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise CaptureError(f"{self.path}: no frame {frame!r}{hint}")

    def _camera(self, camera: str) -> Camera:
        for c in self.cameras:
            if c.name == camera:
                return c
        raise CaptureError(f"{self.path}: no camera {camera!r}; cameras are {self.camera_names}")

    def _read(self, cam: Camera, path: Path) -> np.ndarray:
        img = read_image(path)
        if img.shape[:2] != (cam.height, cam.width):
            raise CaptureError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, cameras.json says "
                               f"camera {cam.name!r} is {cam.width}x{cam.height}")
        return img

    def image(self, frame: str, camera: str | None = None) -> np.ndarray:
        """The raw images of ``frame``: ``(N, H, W)`` masks or ``(N, H, W, 3)`` RGB, uint8, in
        camera order; with ``camera`` only that camera's ``(H, W[, 3])``. Stacking needs one
        image size for all cameras."""
        self._check_frame(frame)
        if camera is not None:
            cam = self._camera(camera)
            return self._read(cam, self.files[(cam.name, frame)])
        sizes = {(c.width, c.height) for c in self.cameras}
        if len(sizes) > 1:
            raise CaptureError(f"{self.path}: cameras have different sizes {sorted(sizes)}; "
                               "use image(frame, camera=name)")
        return np.stack([self._read(c, self.files[(c.name, frame)]) for c in self.cameras])

    def background(self, camera: str | None = None) -> np.ndarray | None:
        """The empty-scene images ``background/<camera>.png`` ((N, H, W, 3) RGB, or one camera's
        (H, W, 3)), or None when the capture has none."""
        if camera is not None:
            cam = self._camera(camera)
            p = self.background_files.get(cam.name)
            return None if p is None else self._read(cam, p)
        if not self.has_background:
            return None
        return np.stack([self._read(c, self.background_files[c.name]) for c in self.cameras])

    def masks(self, frame: str, config=None) -> np.ndarray:
        """Binary silhouettes of ``frame``, ``(N, H, W)`` uint8 in {0, 255}. Mask captures are
        thresholded (non-zero = hand); colour captures go through
        :func:`jaxhand.silhouette.extract_masks` with ``config`` (a ``SilhouetteConfig``) and
        this capture's background images when present."""
        imgs = self.image(frame)
        if not self.is_color:
            return np.where(imgs > 0, np.uint8(255), np.uint8(0))
        from . import silhouette

        return silhouette.extract_masks(imgs, config, backgrounds=self.background(),
                                        camera_names=self.camera_names, frame=frame)

    def truth_for(self, frame: str) -> dict | None:
        """The truth of one frame as ``{"pose": {name: value}, "pose_units": {...},
        "fingertips_mm": {...}}`` (keys present as in the file), or None when there is none.
        A single-frame ``truth.json`` applies to every frame."""
        self._check_frame(frame)
        if self.truth is None:
            return None
        units = self.truth.get("pose_units")
        if "frames" in self.truth:
            entry = self.truth["frames"].get(frame)
            if entry is None:
                return None
            entry = dict(entry)
        else:
            entry = {k: v for k, v in self.truth.items() if k in _FRAME_TRUTH_KEYS}
        if units is not None:
            entry["pose_units"] = dict(units)
        return entry

    def truth_pose(self, frame: str, names=None) -> np.ndarray | None:
        """The true pose of ``frame`` as a vector in radians / mm (see :func:`pose_from_dict`),
        or None when the frame has no pose truth."""
        entry = self.truth_for(frame)
        if entry is None or "pose" not in entry:
            return None
        return pose_from_dict(entry["pose"], names, angles=entry["pose_units"]["angles"],
                              where=f"{self.path / 'truth.json'}: pose of frame {frame!r}")


def read_capture(path, *, check_images: bool = True) -> Capture:
    """Open and validate a capture folder (see the module docstring).

    Checks ``cameras.json`` (JSON syntax with line numbers, keys with typo suggestions, units,
    shapes, NaN, rotations), a folder per camera, the same frame names in every camera, only
    images in those folders, and (``check_images``, from the file headers, without decoding)
    every image's size against its camera and one kind (mask or colour) throughout; then
    ``truth.json`` if present. Raises :class:`CaptureError` naming the file, camera and field.
    """
    root = Path(path)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture folder not found")
    cam_path = root / "cameras.json"
    if not cam_path.is_file():
        raise CaptureError(f"{root}: no cameras.json (a capture needs cameras.json and a folder per camera)")
    cameras, workspace = _parse_cameras_doc(read_json(cam_path), str(cam_path))

    folders = [p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")]
    per_cam: dict[str, dict[str, Path]] = {}
    for cam in cameras:
        d = root / cam.name
        if not d.is_dir():
            spare = [f for f in folders if f not in {c.name for c in cameras} and f != BACKGROUND_DIR]
            close = difflib.get_close_matches(cam.name, spare, n=1, cutoff=0.5)
            hint = f" (found folder {close[0]!r}: renamed?)" if close else ""
            raise CaptureError(f"{root}: missing folder {cam.name!r} for camera {cam.name!r}{hint}")
        per_cam[cam.name] = list_images(d, where=f"{d} (camera {cam.name!r})")

    all_frames: set[str] = set().union(*(set(v) for v in per_cam.values()))
    if not all_frames:
        raise CaptureError(f"{root}: empty capture: no images in the camera folders {[c.name for c in cameras]}")
    for cam in cameras:
        missing = sorted(all_frames - set(per_cam[cam.name]), key=_natural_key)
        if missing:
            shown = missing[:5] + (["..."] if len(missing) > 5 else [])
            raise CaptureError(f"{root}: camera {cam.name!r} lacks frame(s) {shown} that other cameras have "
                               f"(folder {root / cam.name})")
    frames = sorted(all_frames, key=_natural_key)
    files = {(c.name, f): per_cam[c.name][f] for c in cameras for f in frames}

    backgrounds: dict[str, Path] = {}
    bg_dir = root / BACKGROUND_DIR
    if bg_dir.is_dir():
        bgs = list_images(bg_dir, where=f"{bg_dir} (background images)")
        for stem in bgs:
            if stem not in per_cam:
                close = difflib.get_close_matches(stem, list(per_cam), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise CaptureError(f"{bg_dir}: background {stem!r} is not a camera{hint}")
        backgrounds = {c.name: bgs[c.name] for c in cameras if c.name in bgs}

    is_color = None
    if check_images:
        kind_first = None
        for (cname, frame), p in list(files.items()) + [((c, "background"), p) for c, p in backgrounds.items()]:
            cam = next(c for c in cameras if c.name == cname)
            w, h, ch = _image_header(p)
            if (w, h) != (cam.width, cam.height):
                raise CaptureError(f"{p}: image is {w}x{h}, cameras.json says camera {cname!r} is "
                                   f"{cam.width}x{cam.height}")
            if frame == "background":
                if ch != 3:
                    raise CaptureError(f"{p}: background images must be colour (RGB)")
                continue
            if kind_first is None:
                kind_first = (ch, p)
            elif ch != kind_first[0]:
                kinds = {1: "a mask", 3: "a colour image"}
                raise CaptureError(f"{root}: mixed image kinds: {kind_first[1]} is {kinds[kind_first[0]]}, "
                                   f"{p} is {kinds[ch]}; a capture holds masks or colour images, not both")
        is_color = kind_first[0] == 3
    else:
        is_color = _image_header(files[(cameras[0].name, frames[0])])[2] == 3

    truth = None
    truth_path = root / "truth.json"
    if truth_path.exists():
        truth = _parse_truth(read_json(truth_path), str(truth_path), frames, names=_lazy_dof_names())

    return Capture(path=root, cameras=list(cameras), frames=frames, workspace=workspace, truth=truth,
                   is_color=bool(is_color), files=files, background_files=backgrounds)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where
    that is unavailable, and the caller falls back to two renames."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0


def _check_frame_name(name, where: str):
    if (not isinstance(name, str) or not name or name.startswith(".") or "/" in name or "\\" in name):
        raise CaptureError(f"{where}: frame name {name!r} cannot be a file name "
                           "(non-empty, no '/', not starting with '.')")


def write_capture(path, cameras: Sequence[Camera], frames: Mapping[str, Any], *, truth=None,
                  workspace=None, backgrounds=None, suffix: str = ".png") -> Path:
    """Write a capture folder.

    ``frames``: ``{frame name: images}``, images ``(N, H, W)`` masks or ``(N, H, W, 3)`` RGB
    ``uint8`` (bool masks become 0/255), or a list of N per-camera arrays when sizes differ;
    N = ``len(cameras)``, every image the size of its camera, one kind throughout.
    ``truth``: a truth document (either layout of the module docstring; ``pose_units`` is
    added when absent) or None. ``workspace``: ``{"center": [x, y, z], "size": mm}`` or None.
    ``backgrounds``: optional ``(N, H, W, 3)`` RGB empty-scene images.

    The folder is built under a temporary name beside ``path`` and swapped in: in one atomic
    step on Linux (``renameat2`` exchange), elsewhere by two renames (the old folder moved
    aside, then deleted last); a failure leaves any earlier capture at ``path`` as it was. An
    existing non-empty folder that is not a capture (no cameras.json) is refused.
    """
    root = Path(path)
    where = str(root)
    cameras = list(cameras)
    if not cameras:
        raise CaptureError(f"{where}: no cameras given")
    if not frames:
        raise CaptureError(f"{where}: empty capture: no frames given")
    names = [c.name for c in cameras]
    doc = {"units": "mm", "cameras": cameras_to_dicts(cameras)}
    if workspace is not None:
        doc["workspace"] = _parse_workspace(_jsonable(workspace, "workspace"), f"{where}: workspace")
    _parse_cameras_doc(doc, f"{where}: cameras")  # same checks as the reader

    def as_list(imgs, what):
        if isinstance(imgs, (list, tuple)):
            arrs = [np.asarray(a) for a in imgs]
        else:
            arr = np.asarray(imgs)
            arrs = list(arr) if arr.ndim in (3, 4) else None
            if arrs is None:
                raise CaptureError(f"{where}: {what} has shape {arr.shape}; expected (N, H, W) or (N, H, W, 3)")
        if len(arrs) != len(cameras):
            raise CaptureError(f"{where}: {what} has {len(arrs)} images for {len(cameras)} cameras {names}")
        for cam, a in zip(cameras, arrs):
            if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
                raise CaptureError(f"{where}: {what}, camera {cam.name!r}: shape {a.shape}, expected (H, W) or (H, W, 3)")
            if a.shape[:2] != (cam.height, cam.width):
                raise CaptureError(f"{where}: {what}, camera {cam.name!r}: image is {a.shape[1]}x{a.shape[0]}, "
                                   f"camera is {cam.width}x{cam.height}")
            if a.dtype not in (np.uint8, np.bool_):
                raise CaptureError(f"{where}: {what}, camera {cam.name!r}: dtype {a.dtype}, expected uint8")
        return arrs

    prepared = {}
    kind = None
    for fr, imgs in frames.items():
        _check_frame_name(fr, where)
        arrs = as_list(imgs, f"frame {fr!r}")
        k = {a.ndim for a in arrs}
        if len(k) > 1 or (kind is not None and k != kind):
            raise CaptureError(f"{where}: frame {fr!r}: mixed masks and colour images; use one kind")
        kind = k
        prepared[fr] = arrs
    bg = None if backgrounds is None else as_list(backgrounds, "backgrounds")
    if bg is not None and any(a.ndim != 3 for a in bg):
        raise CaptureError(f"{where}: backgrounds must be RGB images (N, H, W, 3)")
    truth_doc = None
    if truth is not None:
        truth_doc = _jsonable(truth, "truth")
        if isinstance(truth_doc, dict) and "pose_units" not in truth_doc and (
                "pose" in truth_doc or any("pose" in e for e in truth_doc.get("frames", {}).values()
                                           if isinstance(e, dict))):
            truth_doc["pose_units"] = dict(POSE_UNITS)
        _parse_truth(truth_doc, f"{where}: truth", list(prepared), names=_lazy_dof_names())

    if root.exists():
        if not root.is_dir():
            raise CaptureError(f"{where}: exists and is not a folder")
        if any(root.iterdir()) and not (root / "cameras.json").is_file():
            raise CaptureError(f"{where}: exists, is not empty and holds no cameras.json; refusing to replace it")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".tmp", dir=root.parent))
    try:
        write_json_atomic(tmp / "cameras.json", doc)
        for cam in cameras:
            (tmp / cam.name).mkdir()
        for fr, arrs in prepared.items():
            for cam, a in zip(cameras, arrs):
                write_image_atomic(tmp / cam.name / f"{fr}{suffix}", a)
        if bg is not None:
            for cam, a in zip(cameras, bg):
                write_image_atomic(tmp / BACKGROUND_DIR / f"{cam.name}.png", a)
        if truth_doc is not None:
            write_json_atomic(tmp / "truth.json", truth_doc)
        if root.exists() and _exchange(tmp, root):
            shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old capture
            return root
        old = None
        if root.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".old", dir=root.parent))
            os.rmdir(old)
            os.rename(root, old)
        try:
            os.rename(tmp, root)
        except BaseException:
            if old is not None:
                os.rename(old, root)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root
