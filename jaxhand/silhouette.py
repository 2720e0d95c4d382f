"""Camera images -> binary hand silhouettes (OpenCV), and checks that a mask is usable.

Images in memory are ``uint8`` RGB ``(H, W, 3)``; masks are ``uint8`` ``(H, W)`` with
{0, 255} (255 = hand). The pipeline for one image is

1. a *key*: ``chroma`` (the hand is whatever is not the blue board: HSV thresholds, set in
   :class:`SilhouetteConfig` or estimated from an empty-board frame with
   :func:`estimate_chroma`), or ``background`` (the hand is whatever differs from the camera's
   empty-scene image), or ``both`` (not blue *and* different from the background);
2. clean-up (:func:`clean_mask`): morphological opening (speckles) then closing (pin holes,
   cracks), keep the components that belong to the hand (the largest, and any other above a
   fraction of its area), fill the holes up to a size;
3. checks (:func:`validate_mask`): empty, cut off by the border, covering most of the image.

Footage comes from an image folder per camera or a video file per camera
(:func:`open_footage`), frames aligned by name (folders) or index (videos).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import cv2
import numpy as np

from .errors import CaptureError, SilhouetteError
from .files import list_images, read_image

__all__ = [
    "SilhouetteConfig",
    "MaskIssue",
    "chroma_key_mask",
    "background_difference_mask",
    "estimate_chroma",
    "clean_mask",
    "extract_mask",
    "extract_masks",
    "validate_mask",
    "binary_mask",
    "MASK_THRESHOLD",
    "check_frame_counts",
    "Footage",
    "open_footage",
    "VIDEO_SUFFIXES",
]

VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".webm")
#: A mask pixel brighter than this is hand: the grey levels of a JPEG's ringing or of an
#: antialiased outline count by their brightness. A 0/1 mask (largest value 1) counts
#: every non-zero pixel.
MASK_THRESHOLD = 127
_METHODS = ("chroma", "background", "both")
_ON_INVALID = ("raise", "warn", "ignore")


@dataclasses.dataclass(frozen=True)
class SilhouetteConfig:
    """Every parameter of the silhouette pipeline (immutable; change with
    ``dataclasses.replace``).

    Key: ``method`` one of ``chroma``, ``background``, ``both``.
    Chroma key, in OpenCV HSV units (H in 0..179 = degrees / 2, S and V in 0..255): a pixel is
    board iff its hue is within ``hue_width`` of ``hue_center`` (circularly), its saturation is
    >= ``sat_min`` and its value >= ``val_min``; everything else is hand.
    Background difference: a pixel is hand iff, after a Gaussian blur of ``diff_blur_sigma``
    px, some RGB channel differs from the background image by more than ``diff_threshold``.
    Clean-up: opening then closing with discs of radius ``open_px`` and ``close_px`` (0 = off);
    components (8-connected) are kept if their area is >= ``keep_fraction`` x the largest one
    and >= ``min_component_px``; holes up to ``max_hole_fraction`` x the hand area are filled
    (``None`` fills every hole, 0 none).
    Checks: ``min_area_px`` (below: "empty"), ``max_border_sides`` (touching more image sides
    than this: "cut_off"), ``max_cover_fraction`` (more of the image than this:
    "too_large", usually a lighting change). ``on_invalid``: what :func:`extract_masks` does
    with a failed check: ``raise`` (:class:`SilhouetteError`), ``warn`` or ``ignore``.
    """

    method: str = "chroma"
    hue_center: float = 115.0
    hue_width: float = 25.0
    sat_min: float = 70.0
    val_min: float = 25.0
    diff_threshold: float = 40.0
    diff_blur_sigma: float = 1.0
    open_px: int = 1
    close_px: int = 1
    keep_fraction: float = 0.1
    min_component_px: int = 30
    max_hole_fraction: float | None = 0.02
    min_area_px: int = 100
    max_border_sides: int = 2
    max_cover_fraction: float = 0.5
    on_invalid: str = "raise"

    def __post_init__(self):
        if self.method not in _METHODS:
            raise SilhouetteError(f"SilhouetteConfig.method is {self.method!r}; expected one of {_METHODS}")
        if self.on_invalid not in _ON_INVALID:
            raise SilhouetteError(f"SilhouetteConfig.on_invalid is {self.on_invalid!r}; expected one of {_ON_INVALID}")
        for name in ("hue_center", "hue_width", "sat_min", "val_min", "diff_threshold",
                     "diff_blur_sigma", "keep_fraction", "max_cover_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise SilhouetteError(f"SilhouetteConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("open_px", "close_px", "min_component_px", "min_area_px", "max_border_sides"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise SilhouetteError(f"SilhouetteConfig.{name} must be an integer >= 0, got {v!r}")
        if self.max_hole_fraction is not None and not self.max_hole_fraction >= 0:
            raise SilhouetteError(f"SilhouetteConfig.max_hole_fraction must be >= 0 or None, got {self.max_hole_fraction!r}")


@dataclasses.dataclass(frozen=True)
class MaskIssue:
    """One failed check: ``code`` is ``empty``, ``cut_off`` or ``too_large``; ``message``
    names the camera and frame."""

    code: str
    message: str


def _rgb(image, where: str) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise SilhouetteError(f"{where}: expected an RGB uint8 image (H, W, 3), got {img.dtype} {img.shape}")
    return img


def chroma_key_mask(image, config: SilhouetteConfig | None = None, *, where: str = "image") -> np.ndarray:
    """Raw chroma-key mask of an RGB image: 255 where the pixel is *not* the blue board."""
    cfg = config or SilhouetteConfig()
    hsv = cv2.cvtColor(_rgb(image, where), cv2.COLOR_RGB2HSV)
    h = hsv[..., 0].astype(np.int16)
    dh = np.abs(h - int(round(cfg.hue_center)) % 180)
    dh = np.minimum(dh, 180 - dh)  # hue is circular
    board = (dh <= cfg.hue_width) & (hsv[..., 1] >= cfg.sat_min) & (hsv[..., 2] >= cfg.val_min)
    return np.where(board, np.uint8(0), np.uint8(255))


def background_difference_mask(image, background, config: SilhouetteConfig | None = None, *,
                               where: str = "image") -> np.ndarray:
    """Raw background-difference mask: 255 where the (blurred) RGB image differs from the
    (blurred) empty-scene ``background`` by more than ``diff_threshold`` in some channel."""
    cfg = config or SilhouetteConfig()
    img = _rgb(image, where)
    bg = _rgb(background, f"{where} background")
    if bg.shape != img.shape:
        raise SilhouetteError(f"{where}: background is {bg.shape[1]}x{bg.shape[0]}, image is {img.shape[1]}x{img.shape[0]}")
    if cfg.diff_blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), cfg.diff_blur_sigma)
        bg = cv2.GaussianBlur(bg, (0, 0), cfg.diff_blur_sigma)
    diff = cv2.absdiff(img, bg).max(axis=2)
    return np.where(diff > cfg.diff_threshold, np.uint8(255), np.uint8(0))


def estimate_chroma(background, config: SilhouetteConfig | None = None, *, margin_hue: float = 8.0,
                    coverage: float = 0.999, where: str = "background") -> SilhouetteConfig:
    """Chroma-key thresholds fitted to an image of the empty blue board (or an image that is
    mostly board): the hue range covering ``coverage`` of its pixels plus ``margin_hue``, and
    saturation / value floors well below their lowest percentile (lighting varies over the
    board). Returns ``config`` with those four fields replaced."""
    cfg = config or SilhouetteConfig()
    hsv = cv2.cvtColor(_rgb(background, where), cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(np.float64)
    h = hsv[:, 0] * (math.pi / 90.0)
    center = math.atan2(np.sin(h).mean(), np.cos(h).mean()) * (90.0 / math.pi) % 180.0
    dh = np.abs(hsv[:, 0] - center)
    dh = np.minimum(dh, 180.0 - dh)
    tail = (1.0 - coverage) * 100.0
    width = float(np.percentile(dh, 100.0 - tail)) + margin_hue
    s_lo, v_lo = np.percentile(hsv[:, 1], tail), np.percentile(hsv[:, 2], tail)
    if width > 45.0 or s_lo < 30.0:
        raise SilhouetteError(f"{where}: does not look like a blue board (hue spread {width:.0f}, "
                              f"saturation floor {s_lo:.0f}); set the thresholds by hand")
    return dataclasses.replace(cfg, hue_center=float(center), hue_width=float(min(width, 45.0)),
                               sat_min=float(0.6 * s_lo), val_min=float(max(5.0, 0.5 * v_lo)))


def _disc(r: int):
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def clean_mask(mask, config: SilhouetteConfig | None = None) -> np.ndarray:
    """Open, close, keep the hand's components, fill holes. ``mask`` non-zero = hand; returns
    {0, 255} uint8."""
    cfg = config or SilhouetteConfig()
    m = np.where(np.asarray(mask) > 0, np.uint8(255), np.uint8(0))
    if m.ndim != 2:
        raise SilhouetteError(f"clean_mask: expected a (H, W) mask, got shape {m.shape}")
    if cfg.open_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disc(cfg.open_px))
    if cfg.close_px > 0:
        # pad so that closing does not glue the hand to the image border
        p = cfg.close_px
        m = cv2.morphologyEx(cv2.copyMakeBorder(m, p, p, p, p, cv2.BORDER_REPLICATE),
                             cv2.MORPH_CLOSE, _disc(p))[p:-p, p:-p]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = (areas >= cfg.keep_fraction * areas.max()) & (areas >= cfg.min_component_px)
    lut = np.zeros(n, np.uint8)
    lut[1:][keep] = 255
    m = lut[labels]
    if cfg.max_hole_fraction is None or cfg.max_hole_fraction > 0:
        inv = np.where(m == 0, np.uint8(255), np.uint8(0))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
        x, y, w, h = (stats[:, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        H, W = m.shape
        inner = (x > 0) & (y > 0) & (x + w < W) & (y + h < H)  # not touching the border
        limit = np.inf if cfg.max_hole_fraction is None else cfg.max_hole_fraction * np.count_nonzero(m)
        fill = inner & (stats[:, cv2.CC_STAT_AREA] <= limit)
        fill[0] = False
        m = np.where(fill[labels], np.uint8(255), m)
    return m


def binary_mask(image) -> np.ndarray:
    """A stored mask (H, W) uint8 as {0, 255}: hand where the pixel is above
    :data:`MASK_THRESHOLD`, or where it is non-zero in a 0/1 mask."""
    m = np.asarray(image)
    cut = 0 if m.size and int(m.max()) <= 1 else MASK_THRESHOLD
    return np.where(m > cut, np.uint8(255), np.uint8(0))


def validate_mask(mask, camera_name: str = "camera", frame: str | None = None,
                  config: SilhouetteConfig | None = None, *, strict: bool = True) -> list[MaskIssue]:
    """Check one mask; returns the issues found (empty list = usable). With ``strict`` the
    first issue is raised as :class:`SilhouetteError` instead.

    ``empty``: fewer than ``min_area_px`` hand pixels; ``cut_off``: the mask touches more than
    ``max_border_sides`` sides of the image (the hand leaves the view; the forearm alone
    touches one); ``too_large``: it covers more than ``max_cover_fraction`` of the image
    (typically a lighting change that broke the key)."""
    cfg = config or SilhouetteConfig()
    m = np.asarray(mask)
    if m.ndim != 2:
        raise SilhouetteError(f"camera {camera_name!r}: mask must be (H, W), got shape {m.shape}")
    where = f"camera {camera_name!r}" + (f", frame {frame!r}" if frame is not None else "")
    on = m > 0
    area = int(np.count_nonzero(on))
    issues = []
    if area < cfg.min_area_px:
        issues.append(MaskIssue("empty", f"{where}: empty mask ({area} hand pixels < min_area_px={cfg.min_area_px}); "
                                         "is the hand in view and the key right?"))
    else:
        frac = area / on.size
        if frac > cfg.max_cover_fraction:
            issues.append(MaskIssue("too_large", f"{where}: mask covers {frac:.0%} of the image "
                                                 f"(> max_cover_fraction={cfg.max_cover_fraction:.0%}); "
                                                 "a lighting change or a wrong key?"))
        sides = [name for name, edge in (("top", on[0]), ("bottom", on[-1]), ("left", on[:, 0]), ("right", on[:, -1]))
                 if edge.any()]
        if len(sides) > cfg.max_border_sides:
            issues.append(MaskIssue("cut_off", f"{where}: mask touches {len(sides)} image sides {sides} "
                                               f"(> max_border_sides={cfg.max_border_sides}); the hand is cut off "
                                               "by the image border"))
    if strict and issues:
        raise SilhouetteError(issues[0].message)
    return issues


def extract_mask(image, config: SilhouetteConfig | None = None, *, background=None,
                 where: str = "image") -> np.ndarray:
    """Key and clean one RGB image; ``background`` (RGB) is needed by the ``background`` and
    ``both`` methods. Returns a {0, 255} uint8 mask (H, W)."""
    cfg = config or SilhouetteConfig()
    if cfg.method in ("background", "both") and background is None:
        raise SilhouetteError(f"{where}: method {cfg.method!r} needs a background image for this camera")
    if cfg.method == "chroma":
        raw = chroma_key_mask(image, cfg, where=where)
    elif cfg.method == "background":
        raw = background_difference_mask(image, background, cfg, where=where)
    else:
        raw = chroma_key_mask(image, cfg, where=where) & background_difference_mask(image, background, cfg, where=where)
    return clean_mask(raw, cfg)


def extract_masks(images, config: SilhouetteConfig | None = None, *, backgrounds=None,
                  camera_names: Sequence[str] | None = None, frame: str | None = None,
                  validate: bool = True) -> np.ndarray:
    """Masks ``(N, H, W)`` {0, 255} of one frame's RGB images ``(N, H, W, 3)``, each checked by
    :func:`validate_mask` (``config.on_invalid`` decides: raise, warn or ignore)."""
    cfg = config or SilhouetteConfig()
    imgs = np.asarray(images)
    if imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise SilhouetteError(f"frame {frame!r}: expected RGB images (N, H, W, 3), got shape {imgs.shape}")
    names = list(camera_names) if camera_names is not None else [f"camera{i}" for i in range(len(imgs))]
    if len(names) != len(imgs):
        raise SilhouetteError(f"frame {frame!r}: {len(imgs)} images for {len(names)} camera names")
    if backgrounds is not None and len(backgrounds) != len(imgs):
        raise SilhouetteError(f"frame {frame!r}: {len(backgrounds)} backgrounds for {len(imgs)} images")
    out = np.empty(imgs.shape[:3], np.uint8)
    for i, (img, name) in enumerate(zip(imgs, names)):
        where = f"camera {name!r}" + (f", frame {frame!r}" if frame is not None else "")
        out[i] = extract_mask(img, cfg, background=None if backgrounds is None else backgrounds[i], where=where)
        if validate and cfg.on_invalid != "ignore":
            issues = validate_mask(out[i], name, frame, cfg, strict=cfg.on_invalid == "raise")
            for iss in issues:
                warnings.warn(iss.message, stacklevel=2)
    return out


def check_frame_counts(counts: Mapping[str, int], *, where: str = "footage") -> int:
    """The common frame count of all cameras; a :class:`SilhouetteError` listing every
    camera's count when they differ or when there is no frame."""
    values = set(counts.values())
    if len(values) > 1:
        listed = ", ".join(f"{k!r}: {v}" for k, v in counts.items())
        raise SilhouetteError(f"{where}: cameras have different numbers of frames ({listed}); "
                              "frames are matched by index, so every camera needs the same count")
    n = values.pop() if values else 0
    if n == 0:
        raise SilhouetteError(f"{where}: no frames in {list(counts)}")
    return n


class Footage:
    """Synchronised frames, one source per camera: an image folder (frames matched by name)
    or a video file (frames matched by index, named ``000000``, ``000001``, ...). Iterate for
    ``(frame name, (N, H, W, 3) RGB)``; :meth:`read` gives one frame by index (videos seek,
    which some codecs do inexactly: prefer iteration)."""

    def __init__(self, sources: Mapping[str, str | Path]):
        if not sources:
            raise SilhouetteError("open_footage: no sources given")
        self.camera_names = list(sources)
        self._paths = {k: Path(v) for k, v in sources.items()}
        self._kind = {}
        self._files: dict[str, list[Path]] = {}
        counts = {}
        names_by_cam = {}
        for cam, p in self._paths.items():
            if p.is_dir():
                try:
                    files = list_images(p, where=f"{p} (camera {cam!r})")
                except CaptureError as e:
                    raise SilhouetteError(str(e)) from None
                self._kind[cam] = "folder"
                self._files[cam] = list(files.values())
                names_by_cam[cam] = list(files)
                counts[cam] = len(files)
            elif p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES:
                cap = cv2.VideoCapture(str(p))
                if not cap.isOpened():
                    raise SilhouetteError(f"{p} (camera {cam!r}): OpenCV cannot open this video")
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
                if n <= 0:  # some containers do not store it: count
                    n = 0
                    while cap.grab():
                        n += 1
                cap.release()
                self._kind[cam] = "video"
                counts[cam] = n
            elif not p.exists():
                raise SilhouetteError(f"{p} (camera {cam!r}): not found")
            else:
                raise SilhouetteError(f"{p} (camera {cam!r}): neither an image folder nor a video {VIDEO_SUFFIXES}")
        self.n_frames = check_frame_counts(counts, where="footage")
        if names_by_cam and len(names_by_cam) == len(sources):
            first = next(iter(names_by_cam.values()))
            for cam, names in names_by_cam.items():
                if names != first:
                    diff = sorted(set(first) ^ set(names))[:5]
                    raise SilhouetteError(f"footage: camera {cam!r} has other frame names than "
                                          f"{self.camera_names[0]!r} (e.g. {diff}); image folders must share names")
            self.frame_names = first
        else:
            self.frame_names = [f"{i:06d}" for i in range(self.n_frames)]

    def __len__(self) -> int:
        return self.n_frames

    def _folder_image(self, cam, idx) -> np.ndarray:
        try:
            img = read_image(self._files[cam][idx])
        except CaptureError as e:
            raise SilhouetteError(str(e)) from None
        if img.ndim == 2:
            raise SilhouetteError(f"{self._files[cam][idx]} (camera {cam!r}): a grey image; colour (RGB) expected")
        return img

    def _stack(self, imgs, idx):
        shapes = {im.shape for im in imgs}
        if len(shapes) > 1:
            raise SilhouetteError(f"frame {self.frame_names[idx]!r}: cameras have different image sizes "
                                  f"{[im.shape[:2] for im in imgs]}; read them per camera")
        return np.stack(imgs)

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` as ``(N, H, W, 3)`` RGB uint8."""
        if not 0 <= index < self.n_frames:
            raise SilhouetteError(f"footage: frame index {index} out of range 0..{self.n_frames - 1}")
        imgs = []
        for cam in self.camera_names:
            if self._kind[cam] == "folder":
                imgs.append(self._folder_image(cam, index))
            else:
                cap = cv2.VideoCapture(str(self._paths[cam]))
                cap.set(cv2.CAP_PROP_POS_FRAMES, index)
                ok, bgr = cap.read()
                cap.release()
                if not ok:
                    raise SilhouetteError(f"{self._paths[cam]} (camera {cam!r}): cannot read frame {index}")
                imgs.append(np.ascontiguousarray(bgr[..., ::-1]))
        return self._stack(imgs, index)

    def __iter__(self) -> Iterator[tuple[str, np.ndarray]]:
        caps = {cam: cv2.VideoCapture(str(self._paths[cam])) for cam in self.camera_names
                if self._kind[cam] == "video"}
        try:
            for idx in range(self.n_frames):
                imgs = []
                for cam in self.camera_names:
                    if cam in caps:
                        ok, bgr = caps[cam].read()
                        if not ok:
                            raise SilhouetteError(f"{self._paths[cam]} (camera {cam!r}): video ended at frame {idx} "
                                                  f"of {self.n_frames}; cameras have different numbers of frames")
                        imgs.append(np.ascontiguousarray(bgr[..., ::-1]))
                    else:
                        imgs.append(self._folder_image(cam, idx))
                yield self.frame_names[idx], self._stack(imgs, idx)
            for cam, cap in caps.items():
                if cap.grab():
                    raise SilhouetteError(f"{self._paths[cam]} (camera {cam!r}): video has more than the "
                                          f"{self.n_frames} frames it declares; cameras have different numbers of frames")
        finally:
            for cap in caps.values():
                cap.release()


def open_footage(sources: Mapping[str, str | Path]) -> Footage:
    """``{camera name: image folder or video file}`` -> :class:`Footage`; checks that every
    camera has the same number of frames (and, for folders, the same frame names)."""
    return Footage(sources)
