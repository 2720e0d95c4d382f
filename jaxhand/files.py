"""Leaf file helpers: atomic writes, JSON / TOML / image readers, and the checks every
document reader shares (keys with the closest valid one suggested, finite numbers).

Every file is written to a temporary name in its own folder, fsynced and renamed into
place (``os.replace``), so a reader never sees a half-written file. Images are ``uint8``
in memory: masks ``(H, W)``, colour images ``(H, W, 3)`` RGB (BGR only on disk, as OpenCV
writes them). This module imports nothing from jaxhand but its errors; the capture format
is :mod:`jaxhand.capture`.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import re
import shutil
import struct
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from .errors import CaptureError, ConfigError

__all__ = [
    "write_bytes_atomic", "write_json_atomic", "write_image_atomic", "replace_folder_atomic", "writable_folder",
    "to_jsonable",
    "read_json", "read_toml", "read_image", "image_header", "list_images", "natural_key",
    "check_keys", "finite_vector", "finite_number", "IMAGE_SUFFIXES",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: The process's umask (read once: setting it is the only way to read it).
_UMASK = os.umask(0o022)
os.umask(_UMASK)

# --------------------------------------------------------------------------- atomic writes


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, fsync,
    then ``os.replace``. On any failure the old file (if any) is untouched and the temporary
    file is removed. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; a written file gets the mode the umask gives any new file.
        os.fchmod(fd, 0o666 & ~_UMASK)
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


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where
    that is unavailable, and the caller falls back to two renames."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes  # only where renameat2 may exist

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0


def replace_folder_atomic(tmp, root) -> Path:
    """Put the finished folder ``tmp`` at ``root`` (a sibling): in one atomic step on Linux
    (``renameat2`` exchange), elsewhere by two renames (the old folder moved aside, then
    deleted last). On failure ``root`` keeps what it held and ``tmp`` is removed."""
    tmp, root = Path(tmp), Path(root)
    try:
        if root.exists() and _exchange(tmp, root):
            shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old folder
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


def writable_folder(path, what: str = "output folder") -> Path:
    """Make sure ``path`` is a folder this process can write files into (creating it and its
    parents), before any work whose results would go there: an existing file, a folder
    without write permission or an unwritable parent is a :class:`CaptureError` naming
    ``what`` (e.g. the flag)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CaptureError(f"{what} {p}: is a file, not a folder; give a folder for the results")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=p)
        os.close(fd)
        os.unlink(tmp)
    except PermissionError:
        raise CaptureError(f"{what} {p}: cannot write there (permission denied); give a folder you can write "
                           "to") from None
    except OSError as e:
        raise CaptureError(f"{what} {p}: cannot write there ({e.strerror or e})") from None
    return p


def to_jsonable(obj, where: str):
    """Plain JSON types from numpy/tuples/Paths; rejects NaN/inf naming the key path."""
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise CaptureError(f"{where}: key {k!r} is not a string")
            out[k] = to_jsonable(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        arr = np.asarray(obj)
        if arr.dtype.kind in "fiub" and arr.ndim > 0:
            return to_jsonable(arr.tolist(), where)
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
    text = json.dumps(to_jsonable(obj, path.name), indent=indent, allow_nan=False)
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
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{what} {p}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{what} {p}: invalid TOML: {e}") from None


def natural_key(s: str):
    """Sort key that orders embedded numbers by value (``f2`` before ``f10``)."""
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
    return {k: found[k] for k in sorted(found, key=natural_key)}


def image_header(path: Path) -> tuple[int, int, int]:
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
    path = Path(path)
    _, _, channels = image_header(path)
    buf = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR)
    if img is None:
        raise CaptureError(f"{path}: OpenCV could not decode the image")
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    return img


# --------------------------------------------------------------------------- validation


def check_keys(d: Mapping, allowed: Sequence[str], where: str, *, required: Sequence[str] = (),
               error: type[Exception] = CaptureError, what: str = "key"):
    """Refuse a key of ``d`` that is not in ``allowed`` (naming the closest allowed one) and
    report the ``required`` keys that are missing, as ``error`` prefixed by ``where``."""
    allowed = list(allowed)
    for k in d:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), allowed, n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else f"; allowed: {allowed}"
            raise error(f"{where}: unknown {what} {k!r}{hint}")
    missing = [k for k in required if k not in d]
    if missing:
        raise error(f"{where}: missing {what}(s) {missing}")


def finite_vector(value, n: int, where: str) -> np.ndarray:
    """``value`` as a float64 vector of ``n`` finite numbers, else :class:`CaptureError`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: expected {n} numbers, got {value!r}") from None
    if arr.shape != (n,):
        raise CaptureError(f"{where}: expected {n} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CaptureError(f"{where}: contains NaN or inf: {arr.tolist()}")
    return arr


def finite_number(value, where: str) -> float:
    """``value`` as a finite float (not a bool), else :class:`CaptureError`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CaptureError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise CaptureError(f"{where}: value is {value}; expected a finite number")
    return float(value)

