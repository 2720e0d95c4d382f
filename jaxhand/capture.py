"""The capture folder format: read with clear errors, write atomically.

A *capture* is a folder::

    cameras.json            {"units": "mm",
                             "cameras": [{"name", "K", "dist", "R", "t", "width", "height"}, ...],
                             "workspace": {"center": [x, y, z], "size": 512}}   # workspace optional
    <camera name>/<frame>.png   one image per camera per frame, the same frame names in every
                                camera: a single-channel mask (hand above 127, or non-zero in a
                                0/1 mask; store masks as PNG: JPEG's ringing is thresholded but
                                moves the outline, and a JPEG mask is warned about) or a colour
                                image of the hand in front of a blue board
    background/<camera>.png     optional: an empty-scene colour image per camera (background
                                difference, chroma-key estimation)
    truth.json              optional: the true pose per frame (:mod:`jaxhand.truth`)

In memory, images are ``uint8``: masks ``(H, W)``, colour images ``(H, W, 3)`` **RGB**.
:meth:`Capture.masks` returns masks with values {0, 255} (255 = hand). Frame names sort
naturally (``f2`` before ``f10``). :func:`write_capture` builds the whole folder under a
temporary name and swaps it in. The leaf file helpers (atomic writes, readers) are
:mod:`jaxhand.files`; pose dictionaries and the truth document are :mod:`jaxhand.truth`.
"""

from __future__ import annotations

import dataclasses
import difflib
import warnings
import shutil
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .camera import Camera, cameras_from_dicts, cameras_to_dicts
from .errors import CameraError, CaptureError, JaxhandWarning, SilhouetteError
from .files import (check_keys, finite_number, finite_vector, image_header, list_images, natural_key,
                    read_image, read_json, replace_folder_atomic, to_jsonable, write_image_atomic,
                    write_json_atomic)
from .silhouette import SilhouetteConfig, binary_mask, extract_masks, validate_mask
from .truth import FINGERTIP_NAMES, POSE_UNITS, TRUTH_FRAME_KEYS, parse_truth, pose_from_dict

__all__ = ["Capture", "read_capture", "write_capture", "read_cameras", "parse_cameras_doc", "BACKGROUND_DIR"]

BACKGROUND_DIR = "background"

_TOP_KEYS = ("units", "cameras", "workspace")
_CAM_KEYS = ("name", "K", "dist", "R", "t", "width", "height")
_WORKSPACE_KEYS = ("center", "size")


def _parse_workspace(ws, where: str) -> dict:
    if not isinstance(ws, Mapping):
        raise CaptureError(f"{where}: 'workspace' must be an object {{'center': [x, y, z], 'size': mm}}")
    check_keys(ws, _WORKSPACE_KEYS, f"{where}: workspace", required=_WORKSPACE_KEYS)
    center = finite_vector(ws["center"], 3, f"{where}: workspace.center")
    size = finite_number(ws["size"], f"{where}: workspace.size")
    if size <= 0:
        raise CaptureError(f"{where}: workspace.size must be > 0 mm, got {size}")
    return {"center": center.tolist(), "size": size}


def parse_cameras_doc(doc, where: str) -> tuple[list[Camera], dict | None]:
    """A parsed ``cameras.json`` document -> ``(cameras, workspace or None)``, every field
    checked; errors are :class:`CaptureError` prefixed by ``where``."""
    if not isinstance(doc, Mapping):
        raise CaptureError(f"{where}: top level must be an object with 'units' and 'cameras'")
    check_keys(doc, _TOP_KEYS, where, required=("units", "cameras"))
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
        check_keys(d, _CAM_KEYS, f"{where}: camera {name!r}")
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
    ws = None if ws is None else _parse_workspace(ws, where)
    _check_units_of_translations(cams, ws, where)
    return cams, ws


def _check_units_of_translations(cams, workspace, where: str):
    """A file that says mm but whose cameras all sit within a few mm of the workspace
    centre holds metres (a real rig's cameras are decimetres to metres away)."""
    centre = np.asarray(workspace["center"] if workspace else (0.0, 0.0, 0.0), np.float64)
    dist = [float(np.linalg.norm(np.asarray(c.center, np.float64) - centre)) for c in cams]
    if max(dist) < 10.0:
        raise CaptureError(f"{where}: the cameras are {min(dist):.3g}-{max(dist):.3g} mm from the workspace centre: "
                           "the translations 't' look like metres, but 'units' says \"mm\"; multiply every 't' "
                           "(and the workspace) by 1000")



# --------------------------------------------------------------------------- the capture


def read_cameras(path) -> tuple[list[Camera], dict | None]:
    """Read a ``cameras.json`` file (of a capture, or written by the calibration):
    ``(cameras, workspace or None)``."""
    return parse_cameras_doc(read_json(path, what="cameras.json"), str(path))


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
            raise CaptureError(f"{self.path}: cameras have different image sizes {sorted(sizes)}",
                               hint="read them one at a time: image(frame, camera=name)",
                               cli_hint="jaxhand's fitters need one image size for every camera of a capture")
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
        thresholded (:func:`jaxhand.silhouette.binary_mask`: above 127 is hand, or non-zero in
        a 0/1 mask) and checked (empty, or covering most of the image: a
        :class:`SilhouetteError` naming the file); colour captures go through
        :func:`jaxhand.silhouette.extract_masks` with ``config`` (a ``SilhouetteConfig``) and
        this capture's background images when present."""
        imgs = self.image(frame)
        if self.is_color:
            return extract_masks(imgs, config, backgrounds=self.background(), camera_names=self.camera_names,
                                 frame=frame)
        masks = np.stack([binary_mask(m) for m in imgs])
        cfg = config or SilhouetteConfig()
        for m, cam in zip(masks, self.cameras):
            # The checks of extracted masks that a stored mask can fail too: empty, or (nearly)
            # all hand (a SilhouetteError naming the file; on_invalid "warn" or "ignore" in
            # config relaxes them). A stored mask may touch the border (a tight crop).
            if cfg.on_invalid != "ignore":
                issues = [i for i in validate_mask(m, cam.name, frame, cfg, strict=False) if i.code != "cut_off"]
                for iss in issues:
                    msg = f"{self.files[(cam.name, frame)]}: {_MASK_WORDS.get(iss.code, iss.message)}"
                    if cfg.on_invalid == "raise":
                        raise SilhouetteError(msg)
                    warnings.warn(msg, JaxhandWarning, stacklevel=2)
        return masks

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
            entry = {k: v for k, v in self.truth.items() if k in TRUTH_FRAME_KEYS}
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

    def truth_fingertips(self, frame: str) -> dict[str, np.ndarray] | None:
        """The measured fingertips of ``frame`` (mm, world), ``{finger: (3,) float64}`` for
        the fingers the truth gives (in ``TIP_NAMES`` order), or None when it gives none: the
        hand's own fingertips, which a hand that is not jaxhand's mesh does not put where
        the model drawn at the true pose does."""
        entry = self.truth_for(frame)
        if entry is None or "fingertips_mm" not in entry:
            return None
        tips = entry["fingertips_mm"]
        return {n: np.asarray(tips[n], np.float64) for n in FINGERTIP_NAMES if n in tips} or None


def _camera_folders(root: Path, cameras) -> dict[str, dict[str, Path]]:
    """Per camera its images ``{frame: path}``; a missing folder names the likely rename."""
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
    return per_cam


def _common_frames(root: Path, cameras, per_cam) -> list[str]:
    """The frame names every camera has, in natural order; any camera missing one is an error."""
    all_frames: set[str] = set().union(*(set(v) for v in per_cam.values()))
    if not all_frames:
        raise CaptureError(f"{root}: empty capture: no images in the camera folders {[c.name for c in cameras]}")
    for cam in cameras:
        missing = sorted(all_frames - set(per_cam[cam.name]), key=natural_key)
        if missing:
            shown = missing[:5] + (["..."] if len(missing) > 5 else [])
            raise CaptureError(f"{root}: camera {cam.name!r} lacks frame(s) {shown} that other cameras have "
                               f"(folder {root / cam.name})")
    return sorted(all_frames, key=natural_key)


def _background_files(root: Path, cameras, per_cam) -> dict[str, Path]:
    bg_dir = root / BACKGROUND_DIR
    if not bg_dir.is_dir():
        return {}
    bgs = list_images(bg_dir, where=f"{bg_dir} (background images)")
    for stem in bgs:
        if stem not in per_cam:
            close = difflib.get_close_matches(stem, list(per_cam), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise CaptureError(f"{bg_dir}: background {stem!r} is not a camera{hint}")
    return {c.name: bgs[c.name] for c in cameras if c.name in bgs}


def _image_kind(root: Path, cameras, files, backgrounds) -> bool:
    """Check every image's size (from its header) against its camera and one kind
    throughout; True when the frames are colour images."""
    by_name = {c.name: c for c in cameras}
    kind_first = None
    for (cname, frame), p in list(files.items()) + [((c, "background"), p) for c, p in backgrounds.items()]:
        cam = by_name[cname]
        w, h, ch = image_header(p)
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
    return kind_first[0] == 3


#: What a failed check of a stored mask means (the messages of extracted masks speak of keys).
_MASK_WORDS = {"empty": "the mask is empty (no hand pixel): is the hand in this camera's view?",
               "too_large": "the mask covers most of the image: an all-white or inverted mask? (a mask is white "
                            "where the hand is, black elsewhere)"}


def _warn_lossy_masks(root: Path, files) -> None:
    """One :class:`JaxhandWarning` for mask files stored as JPEG (lossy: the outline rings)."""
    lossy = sorted({cam for (cam, _), p in files.items() if p.suffix.lower() in (".jpg", ".jpeg")})
    if lossy:
        n = sum(p.suffix.lower() in (".jpg", ".jpeg") for p in files.values())
        warnings.warn(f"{root}: {n} mask file(s) of camera(s) {lossy} are JPEG: lossy compression leaves grey "
                      "ringing along the outline (thresholded at 127, it still moves the outline by a pixel or "
                      "so); store masks as PNG", JaxhandWarning, stacklevel=3)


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
    cameras, workspace = parse_cameras_doc(read_json(cam_path), str(cam_path))
    per_cam = _camera_folders(root, cameras)
    frames = _common_frames(root, cameras, per_cam)
    files = {(c.name, f): per_cam[c.name][f] for c in cameras for f in frames}
    backgrounds = _background_files(root, cameras, per_cam)
    if check_images:
        is_color = _image_kind(root, cameras, files, backgrounds)
    else:
        is_color = image_header(files[(cameras[0].name, frames[0])])[2] == 3
    if not is_color:
        _warn_lossy_masks(root, files)
    truth = None
    truth_path = root / "truth.json"
    if truth_path.exists():
        truth = parse_truth(read_json(truth_path), str(truth_path), frames)
    return Capture(path=root, cameras=list(cameras), frames=frames, workspace=workspace, truth=truth,
                   is_color=bool(is_color), files=files, background_files=backgrounds)


def _check_frame_name(name, where: str):
    if (not isinstance(name, str) or not name or name.startswith(".") or "/" in name or "\\" in name):
        raise CaptureError(f"{where}: frame name {name!r} cannot be a file name "
                           "(non-empty, no '/', not starting with '.')")


def _image_list(imgs, what: str, cameras, where: str) -> list[np.ndarray]:
    """One frame's images (a stacked array or a per-camera list) as checked per-camera arrays."""
    if isinstance(imgs, (list, tuple)):
        arrs = [np.asarray(a) for a in imgs]
    else:
        arr = np.asarray(imgs)
        if arr.ndim not in (3, 4):
            raise CaptureError(f"{where}: {what} has shape {arr.shape}; expected (N, H, W) or (N, H, W, 3)")
        arrs = list(arr)
    if len(arrs) != len(cameras):
        raise CaptureError(f"{where}: {what} has {len(arrs)} images for {len(cameras)} cameras "
                           f"{[c.name for c in cameras]}")
    for cam, a in zip(cameras, arrs):
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
            raise CaptureError(f"{where}: {what}, camera {cam.name!r}: shape {a.shape}, expected (H, W) or (H, W, 3)")
        if a.shape[:2] != (cam.height, cam.width):
            raise CaptureError(f"{where}: {what}, camera {cam.name!r}: image is {a.shape[1]}x{a.shape[0]}, "
                               f"camera is {cam.width}x{cam.height}")
        if a.dtype not in (np.uint8, np.bool_):
            raise CaptureError(f"{where}: {what}, camera {cam.name!r}: dtype {a.dtype}, expected uint8")
    return arrs


def _prepared_frames(frames, cameras, where: str) -> dict[str, list[np.ndarray]]:
    prepared, kind = {}, None
    for fr, imgs in frames.items():
        _check_frame_name(fr, where)
        arrs = _image_list(imgs, f"frame {fr!r}", cameras, where)
        k = {a.ndim for a in arrs}
        if len(k) > 1 or (kind is not None and k != kind):
            raise CaptureError(f"{where}: frame {fr!r}: mixed masks and colour images; use one kind")
        kind = k
        prepared[fr] = arrs
    return prepared


def _truth_doc(truth, frames, where: str) -> dict:
    """The truth document to write: ``pose_units`` added when poses are given without it."""
    doc = to_jsonable(truth, "truth")
    if isinstance(doc, dict) and "pose_units" not in doc and (
            "pose" in doc or any("pose" in e for e in doc.get("frames", {}).values() if isinstance(e, dict))):
        doc["pose_units"] = dict(POSE_UNITS)
    parse_truth(doc, f"{where}: truth", list(frames))
    return doc


def write_capture(path, cameras: Sequence[Camera], frames: Mapping[str, Any], *, truth=None,
                  workspace=None, backgrounds=None, suffix: str = ".png") -> Path:
    """Write a capture folder.

    ``frames``: ``{frame name: images}``, images ``(N, H, W)`` masks or ``(N, H, W, 3)`` RGB
    ``uint8`` (bool masks become 0/255), or a list of N per-camera arrays when sizes differ;
    N = ``len(cameras)``, every image the size of its camera, one kind throughout.
    ``truth``: a truth document (either layout of :mod:`jaxhand.truth`; ``pose_units`` is
    added when absent) or None. ``workspace``: ``{"center": [x, y, z], "size": mm}`` or None.
    ``backgrounds``: optional ``(N, H, W, 3)`` RGB empty-scene images.

    The folder is built under a temporary name beside ``path`` and swapped in
    (:func:`jaxhand.files.replace_folder_atomic`): a failure leaves any earlier capture at
    ``path`` as it was. An existing non-empty folder that is not a capture (no
    cameras.json) is refused.
    """
    root = Path(path)
    where = str(root)
    cameras = list(cameras)
    if not cameras:
        raise CaptureError(f"{where}: no cameras given")
    if not frames:
        raise CaptureError(f"{where}: empty capture: no frames given")
    doc = {"units": "mm", "cameras": cameras_to_dicts(cameras)}
    if workspace is not None:
        doc["workspace"] = _parse_workspace(to_jsonable(workspace, "workspace"), f"{where}: workspace")
    parse_cameras_doc(doc, f"{where}: cameras")  # same checks as the reader
    prepared = _prepared_frames(frames, cameras, where)
    bg = None if backgrounds is None else _image_list(backgrounds, "backgrounds", cameras, where)
    if bg is not None and any(a.ndim != 3 for a in bg):
        raise CaptureError(f"{where}: backgrounds must be RGB images (N, H, W, 3)")
    truth_doc = None if truth is None else _truth_doc(truth, prepared, where)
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
        for cam, a in zip(cameras, bg or ()):
            write_image_atomic(tmp / BACKGROUND_DIR / f"{cam.name}.png", a)
        if truth_doc is not None:
            write_json_atomic(tmp / "truth.json", truth_doc)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_folder_atomic(tmp, root)
    return root
