"""The exact silhouette renderer and the shaded blue-board colour renderer: a mesh seen by
calibrated cameras -> masks or RGB frames.

Rasterisation is exact at pixel centres: a pixel is hand iff its centre (integer
coordinates) lies inside some projected front-facing triangle. It runs as a vectorised
scanline fill (one span per triangle and row, a difference array per row), so it does not
depend on OpenCV's polygon rules. :func:`render_mesh_silhouettes` / :func:`render_mesh_color`
draw any closed, outward-oriented triangle mesh (world mm); :func:`render_silhouettes` /
:func:`render_color` draw the posed hand model (and optionally its forearm stub).

What it does not hold: poses, degradations and captures (:mod:`jaxhand.sim`).
"""

from __future__ import annotations

from typing import Sequence

import cv2
import jax
import numpy as np

from .camera import Camera, project
from .cpu_options import top_level_jit
from .errors import JaxhandError
from .hand import HandModel, skin
from .hand.forearm import forearm_mesh, posed_forearm
from .tracing import f32

__all__ = ["project_mesh", "rasterize", "scene_mesh", "forearm_stub", "posed_vertices", "render_silhouettes",
           "render_color", "render_mesh_silhouettes", "render_mesh_color", "BLUE_RGB", "SKIN_RGB"]


@top_level_jit
def _project_all(cams_K, cams_d, cams_R, cams_t, verts):
    def one(K, d, R, t):
        return project(Camera(K, d, R, t), verts)
    return jax.vmap(one)(cams_K, cams_d, cams_R, cams_t)


def project_mesh(verts, cameras: Sequence[Camera]):
    """Project (V, 3) world vertices into every camera: ``(uv (N, V, 2), depth (N, V))``
    as float64 numpy arrays."""
    K, d, R, t = (f32(np.stack([np.asarray(getattr(c, f)) for c in cameras])) for f in ("K", "dist", "R", "t"))
    uv, z = _project_all(K, d, R, t, f32(verts))
    return np.asarray(uv, np.float64), np.asarray(z, np.float64)


def rasterize(uv: np.ndarray, faces: np.ndarray, width: int, height: int, *, cull=True) -> np.ndarray:
    """Fill the triangles ``uv[faces]`` into a (height, width) uint8 mask (255 = covered).

    A pixel is set iff its centre (integer coordinates) is inside a triangle (closed on
    the left of each row's span, exact up to float rounding). With ``cull`` only
    counter-clockwise-in-the-image triangles (front faces of an outward mesh seen by an
    OpenCV camera, whose image y points down) are drawn; the union of the front faces of a
    closed surface is its silhouette.
    """
    # Per triangle and corner, the coordinates as 1-D arrays (gathers from (F, 3, 2) per
    # span were most of the time); every value below is computed as before, op for op.
    f = np.asarray(faces)
    u, v = np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1])
    X = [u[f[:, k]] for k in range(3)]
    Y = [v[f[:, k]] for k in range(3)]
    if cull:
        cross = (X[1] - X[0]) * (Y[2] - Y[0]) - (Y[1] - Y[0]) * (X[2] - X[0])
        front = cross < 0  # y down flips the sign: front faces have cross < 0
        X, Y = [x[front] for x in X], [y[front] for y in Y]
    mask = np.zeros((height, width), np.uint8)
    if len(X[0]) == 0:
        return mask
    ymin = np.minimum(np.minimum(Y[0], Y[1]), Y[2])
    ymax = np.maximum(np.maximum(Y[0], Y[1]), Y[2])
    r0 = np.maximum(np.ceil(ymin), 0).astype(np.int64)
    r1 = np.minimum(np.floor(ymax), height - 1).astype(np.int64)
    nrow = np.maximum(r1 - r0 + 1, 0)
    keep = nrow > 0
    if not keep.any():
        return mask
    X, Y, r0, nrow = [x[keep] for x in X], [y[keep] for y in Y], r0[keep], nrow[keep]
    tid = np.repeat(np.arange(len(r0)), nrow)
    row = r0[tid] + (np.arange(tid.size) - np.repeat(np.cumsum(nrow) - nrow, nrow))
    y = row.astype(np.float64)
    xl = np.full(tid.size, np.inf)
    xr = np.full(tid.size, -np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        ya_t, yb_t = Y[a], Y[b]
        lo_t, hi_t = np.minimum(ya_t, yb_t), np.maximum(ya_t, yb_t)
        den_t = np.where(hi_t > lo_t, yb_t - ya_t, 1.0)
        ya, lo, hi = ya_t[tid], lo_t[tid], hi_t[tid]
        hit = (y >= lo) & (y <= hi) & (hi > lo)
        t = np.where(hit, (y - ya) / den_t[tid], 0.0)
        xa = X[a][tid]
        x = xa + t * (X[b] - X[a])[tid]
        xl = np.where(hit, np.minimum(xl, x), xl)
        xr = np.where(hit, np.maximum(xr, x), xr)
    # A row that no edge crosses (a flat triangle lying on it) has no span.
    spans = xl <= xr
    row, xl, xr = row[spans], xl[spans], xr[spans]
    c0 = np.maximum(np.ceil(xl), 0).astype(np.int64)
    c1 = np.minimum(np.floor(xr), width - 1).astype(np.int64)
    ok = c1 >= c0
    row, c0, c1 = row[ok], c0[ok], c1[ok]
    if row.size == 0:
        return mask
    # Difference array over the touched bounding box only, cumulated along rows.
    y0, y1 = row.min(), row.max() + 1
    x0, x1 = c0.min(), c1.max() + 2
    bw = x1 - x0
    lin0 = (row - y0) * bw + (c0 - x0)
    lin1 = (row - y0) * bw + (c1 + 1 - x0)
    n = (y1 - y0) * bw
    diff = (np.bincount(lin0, minlength=n) - np.bincount(lin1, minlength=n)).reshape(y1 - y0, bw)
    cov = np.cumsum(diff, axis=1)[:, : bw - 1] > 0
    mask[y0:y1, x0:x1 - 1][cov] = 255
    return mask


_skin_jit = top_level_jit(skin)
#: One compiled program: called eagerly, ``posed_forearm`` ran ~25 operations one by one
#: (each compiled on a first run; the quality check calls it for every fit).
_posed_forearm_jit = top_level_jit(posed_forearm)


def posed_vertices(model: HandModel, pose) -> np.ndarray:
    """The posed hand's vertices (V, 3) world mm as float64 NumPy (one jitted :func:`skin`)."""
    return np.asarray(_skin_jit(model, f32(pose)), np.float64)


def _check_in_front(depth, cameras):
    for i, c in enumerate(cameras):
        if np.any(depth[i] <= 1.0):
            raise JaxhandError(f"camera {c.name!r}: part of the hand is behind the camera "
                               f"(min depth {depth[i].min():.1f} mm); move the hand or the camera")


def scene_mesh(model: HandModel, pose, *, forearm: bool | float = False):
    """``(verts (V', 3) world mm, faces)`` of what the cameras see: the posed hand and,
    with ``forearm`` (True, or a length in mm; True = 260 mm), the forearm stub of
    :mod:`jaxhand.hand.forearm` behind the wrist."""
    verts = posed_vertices(model, pose)
    faces = np.asarray(model.faces)
    if forearm:
        fw, ff = forearm_stub(model, pose, 260.0 if forearm is True else float(forearm))
        faces = np.concatenate([faces, ff + len(verts)])
        verts = np.concatenate([verts, fw])
    return verts, faces


def forearm_stub(model: HandModel, pose, length: float = 260.0):
    """``(verts (P, 3) world mm, faces)`` of the forearm stub of :mod:`jaxhand.hand.forearm`
    (``length`` mm) carried by the wrist of ``pose``, wound outward for the model's side."""
    fv, ff = forearm_mesh(model.shape.scale, length)
    if model.side == "left":
        ff = ff[:, ::-1]  # the mirror turns the winding (as the left hand model's own faces)
    return np.asarray(_posed_forearm_jit(model, f32(pose), f32(fv)),
                      np.float64), ff


def _one_size(cameras, what: str) -> tuple[int, int]:
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise JaxhandError(f"{what}: cameras have different sizes {sorted(sizes)}")
    return sizes.pop()


def render_mesh_silhouettes(verts, faces, cameras: Sequence[Camera]) -> np.ndarray:
    """Masks (N, H, W) uint8 {0, 255} of a closed, outward-oriented mesh ``verts`` (V, 3)
    world mm, ``faces`` (F, 3), seen by ``cameras`` (one image size)."""
    w, h = _one_size(cameras, "render_mesh_silhouettes")
    uv, depth = project_mesh(verts, cameras)
    _check_in_front(depth, cameras)
    return np.stack([rasterize(uv[i], np.asarray(faces), w, h) for i in range(len(cameras))])


def render_silhouettes(model: HandModel, pose, cameras: Sequence[Camera], *,
                       forearm: bool | float = False) -> np.ndarray:
    """One uint8 mask per camera, (N, H, W), 255 where the posed hand covers the pixel
    centre, 0 elsewhere. All cameras must share one image size. ``forearm``: also render
    the forearm stub (see :func:`scene_mesh`), as real silhouettes hold the forearm."""
    _one_size(cameras, "render_silhouettes")
    return render_mesh_silhouettes(*scene_mesh(model, pose, forearm=forearm), cameras)


BLUE_RGB = (30, 90, 190)
SKIN_RGB = (215, 160, 120)


def render_color(model: HandModel, pose, cameras: Sequence[Camera], *, background=BLUE_RGB,
                 skin_rgb=SKIN_RGB, light=(0.3, -0.5, 0.8), gradient=0.25, noise=3.0,
                 seed=0, forearm: bool | float = False) -> np.ndarray:
    """Shaded colour frames (N, H, W, 3) uint8 RGB of the posed hand in front of a blue
    board (the paper's §7.1 set-up; see :func:`render_mesh_color`); the hand's pixels are
    exactly :func:`render_silhouettes`' mask."""
    verts, faces = scene_mesh(model, pose, forearm=forearm)
    return render_mesh_color(verts, faces, cameras, background=background, skin_rgb=skin_rgb, light=light,
                             gradient=gradient, noise=noise, seed=seed)


def render_mesh_color(verts, f, cameras: Sequence[Camera], *, background=BLUE_RGB, skin_rgb=SKIN_RGB,
                      light=(0.3, -0.5, 0.8), gradient=0.25, noise=3.0, seed=0) -> np.ndarray:
    """Shaded colour frames (N, H, W, 3) uint8 RGB of a closed mesh in front of a blue
    board, with a lighting gradient over the board and Gaussian pixel noise. Triangles
    are painted back to front with Lambert shading; the mesh's pixels are exactly
    :func:`render_mesh_silhouettes`' mask."""
    rng = np.random.default_rng(seed)
    w, h = _one_size(cameras, "render_mesh_color")
    verts, f = np.asarray(verts, np.float64), np.asarray(f)
    uv, depth = project_mesh(verts, cameras)
    _check_in_front(depth, cameras)
    tri = verts[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    L = np.asarray(light, np.float64)
    L /= np.linalg.norm(L)
    out = []
    yy, xx = np.mgrid[0:h, 0:w]
    for i, cam in enumerate(cameras):
        shade_bg = 1.0 - gradient * (0.5 * xx / w + 0.5 * yy / h)
        img = np.asarray(background, np.float64)[None, None] * shade_bg[..., None]
        img = img.astype(np.float32)
        hand = np.zeros((h, w, 3), np.float32)
        order = np.argsort(-depth[i][f].mean(1))
        lam = 0.35 + 0.65 * np.abs(n @ L)
        pts = np.round(uv[i][f] * 16).astype(np.int32)
        for k in order:
            col = tuple(float(c) * lam[k] for c in skin_rgb)
            cv2.fillConvexPoly(hand, pts[k], col, lineType=cv2.LINE_8, shift=4)
        m = rasterize(uv[i], f, w, h) > 0
        # Pixels of the exact mask that painting missed get the mean skin shade.
        miss = m & (hand.sum(-1) == 0)
        hand[miss] = np.asarray(skin_rgb, np.float32) * 0.7
        img[m] = hand[m]
        img += rng.normal(0, noise, img.shape).astype(np.float32)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.stack(out)

