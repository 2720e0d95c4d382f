"""Pinhole cameras with OpenCV distortion, rig presets and JSON I/O.

Convention (OpenCV): ``x_cam = R @ X_world + t``, ``[u, v, 1] ~ K @ distort(x_cam / z)``,
x right, y down, z forward, pixel centres at integer coordinates. Lengths in mm.
Distortion is OpenCV's ``(k1, k2, p1, p2, k3)``.
"""

from __future__ import annotations

import math
from typing import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .errors import CameraError
from .files import write_json_atomic
from .geometry import distort
from .tracing import f32

__all__ = [
    "Camera",
    "project",
    "project_numpy",
    "look_at",
    "make_camera",
    "paper_rig",
    "ring_rig",
    "rig",
    "RIG_NAMES",
    "cameras_to_dicts",
    "cameras_from_dicts",
    "stack_cameras",
    "save_cameras_json",
    "WORKSPACE_SIZE_MM",
    "WORKSPACE_CENTER",
]

#: The default workspace: the root octant's edge (mm; the paper's 512 mm cube) and its
#: centre, where every rig preset looks.
WORKSPACE_SIZE_MM = 512.0
WORKSPACE_CENTER = (0.0, 0.0, 0.0)


class Camera(eqx.Module):
    """One calibrated camera.

    Fields: ``K`` (3, 3) intrinsics in px; ``dist`` (5,) OpenCV ``(k1, k2, p1, p2, k3)``;
    ``R`` (3, 3) world->camera rotation; ``t`` (3,) world->camera translation in mm.
    ``name``, ``width``, ``height`` are static.
    """

    K: jnp.ndarray
    dist: jnp.ndarray
    R: jnp.ndarray
    t: jnp.ndarray
    name: str = eqx.field(static=True, default="cam")
    width: int = eqx.field(static=True, default=640)
    height: int = eqx.field(static=True, default=480)

    @property
    def center(self) -> jnp.ndarray:
        """Optical centre in world mm, (3,)."""
        return -self.R.T @ self.t

    def project(self, points):
        """See :func:`project`."""
        return project(self, points)


def project(cam: Camera, points):
    """Project world points ``(..., 3)`` mm to pixels.

    Returns ``(uv, depth)``: ``uv`` (..., 2) pixel coordinates (OpenCV convention, distortion
    applied) and ``depth`` (...) the camera-frame z in mm. Points behind the camera get
    finite but meaningless ``uv``; test ``depth > 0``.
    """
    points = jnp.asarray(points)
    xc = points @ cam.R.T + cam.t
    z = xc[..., 2]
    zs = jnp.where(jnp.abs(z) < 1e-6, 1e-6, z)
    x = xc[..., 0] / zs
    y = xc[..., 1] / zs
    xd, yd = distort(x, y, cam.dist)
    K = cam.K
    u = K[0, 0] * xd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return jnp.stack([u, v], axis=-1), z


def project_numpy(cam: Camera, points) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project` in NumPy float64 (no JAX dispatch: for a few thousand points on the
    host, e.g. rendering a mesh): ``(uv (..., 2), depth (...))``."""
    P = np.asarray(points, np.float64)
    xc = P @ np.asarray(cam.R, np.float64).T + np.asarray(cam.t, np.float64)
    z = xc[..., 2]
    zs = np.where(np.abs(z) < 1e-6, 1e-6, z)
    xd, yd = distort(xc[..., 0] / zs, xc[..., 1] / zs, np.asarray(cam.dist, np.float64))
    K = np.asarray(cam.K, np.float64)
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1), z


def _check_camera(name, K, dist, R, t, width, height):
    where = f"camera {name!r}"
    for key, arr, shape in (("K", K, (3, 3)), ("dist", dist, (5,)), ("R", R, (3, 3)), ("t", t, (3,))):
        if arr.shape != shape:
            raise CameraError(f"{where}: field {key!r} has shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise CameraError(f"{where}: field {key!r} contains NaN or inf: {arr.tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0.999 - 1e-3:
        raise CameraError(f"{where}: field 'R' is not a rotation matrix (R R^T != I or det != 1)")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
        raise CameraError(f"{where}: field 'K' must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    if K[0, 1] != 0:
        raise CameraError(f"{where}: field 'K' has skew K[0][1] = {K[0, 1]}; the OpenCV camera "
                          "model (and jaxhand) has none")
    if int(width) <= 0 or int(height) <= 0 or int(width) != width or int(height) != height:
        raise CameraError(f"{where}: width/height must be positive integers, got {width}x{height}")


def make_camera(K, R, t, *, dist=None, name="cam", width=640, height=480) -> Camera:
    """Build a validated :class:`Camera` from array-likes (float32 inside)."""
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
    _check_camera(name, K, dist, R, t, width, height)
    return Camera(f32(K), f32(dist), f32(R), f32(t), name=str(name), width=int(width), height=int(height))


def look_at(eye, target, up) -> tuple[np.ndarray, np.ndarray]:
    """World->camera ``(R, t)`` for a camera at ``eye`` looking at ``target``; ``up`` is
    the world direction that should appear upward in the image (image y is down)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # image x right; image y (down) = z x x = -up
    if np.linalg.norm(x) < 1e-9:
        raise CameraError("look_at: 'up' is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def _intrinsics(width, height, focal):
    return np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])


# The simulator world: Z up; the default hand points up (+Z) with its palm toward -Y.
_VIEWS = {
    "front": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),  # sees the palm
    "side": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # sees the thumb side of a right hand
    "top": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),  # looks down on the fingertips
    "oblique": ((0.0, -math.sqrt(0.5), math.sqrt(0.5)), (0.0, math.sqrt(0.5), math.sqrt(0.5))),
}


def paper_rig(n_views: int = 3, *, distance=600.0, focal=800.0, width=640, height=480,
              center=(0.0, 0.0, 0.0)) -> list[Camera]:
    """The paper's rigs: 3 views (front = palm, side, top; its simulator) or 4 views (+ a
    camera 45 degrees from above, its real system), each ``distance`` mm from ``center``."""
    names = {3: ["front", "side", "top"], 4: ["front", "side", "top", "oblique"]}
    if n_views not in names:
        raise CameraError(f"paper_rig: n_views must be 3 or 4, got {n_views}")
    c = np.asarray(center, dtype=np.float64)
    cams = []
    for nm in names[n_views]:
        d, up = _VIEWS[nm]
        R, t = look_at(c + distance * np.asarray(d), c, up)
        cams.append(make_camera(_intrinsics(width, height, focal), R, t, name=nm, width=width, height=height))
    return cams


def ring_rig(n_views: int, *, distance=600.0, elevation_deg=20.0, focal=800.0, width=640,
             height=480, center=(0.0, 0.0, 0.0)) -> list[Camera]:
    """``n_views`` cameras evenly spaced on a ring around the vertical (Z) axis through
    ``center``, raised by ``elevation_deg``; camera 0 is in front (-Y), seeing the palm."""
    if int(n_views) < 1:
        raise CameraError(f"ring_rig: n_views must be >= 1, got {n_views}")
    c = np.asarray(center, dtype=np.float64)
    el = math.radians(elevation_deg)
    cams = []
    for i in range(int(n_views)):
        az = -math.pi / 2 + 2 * math.pi * i / n_views
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R, t = look_at(c + distance * d, c, (0.0, 0.0, 1.0))
        cams.append(make_camera(_intrinsics(width, height, focal), R, t, name=f"ring{i}", width=width, height=height))
    return cams


RIG_NAMES = ("3view", "4view", "ring<N>")


def rig(name: str, **kw) -> list[Camera]:
    """A rig preset by name: ``3view`` (paper simulator), ``4view`` (paper real system) or
    ``ring<N>`` (e.g. ``ring8``)."""
    if name == "3view":
        return paper_rig(3, **kw)
    if name == "4view":
        return paper_rig(4, **kw)
    if name.startswith("ring") and name[4:].isdigit():
        return ring_rig(int(name[4:]), **kw)
    raise CameraError(f"unknown rig {name!r}; expected one of {RIG_NAMES}")


def cameras_to_dicts(cams: Sequence[Camera]) -> list[dict]:
    """Cameras as JSON-ready dicts in the capture format."""
    out = []
    for c in cams:
        out.append({
            "name": c.name,
            "K": np.asarray(c.K, dtype=np.float64).tolist(),
            "dist": np.asarray(c.dist, dtype=np.float64).tolist(),
            "R": np.asarray(c.R, dtype=np.float64).tolist(),
            "t": np.asarray(c.t, dtype=np.float64).tolist(),
            "width": int(c.width),
            "height": int(c.height),
        })
    return out


_CAM_KEYS = {"name", "K", "dist", "R", "t", "width", "height"}


def cameras_from_dicts(items, *, source="cameras.json") -> list[Camera]:
    """Parse the ``cameras`` list of a capture's ``cameras.json`` with clear errors."""
    if not isinstance(items, list) or not items:
        raise CameraError(f"{source}: 'cameras' must be a non-empty list")
    cams, names = [], set()
    for i, d in enumerate(items):
        if not isinstance(d, dict):
            raise CameraError(f"{source}: cameras[{i}] must be an object")
        name = d.get("name", f"cameras[{i}]")
        unknown = set(d) - _CAM_KEYS
        if unknown:
            raise CameraError(f"{source}: camera {name!r} has unknown key(s) {sorted(unknown)}; "
                              f"allowed: {sorted(_CAM_KEYS)}")
        missing = {"name", "K", "R", "t", "width", "height"} - set(d)
        if missing:
            raise CameraError(f"{source}: camera {name!r} is missing {sorted(missing)}")
        if name in names:
            raise CameraError(f"{source}: camera name {name!r} appears twice")
        names.add(name)
        try:
            arrs = {k: np.asarray(d[k], dtype=np.float64) for k in ("K", "R", "t")}
            dist = np.asarray(d.get("dist", [0, 0, 0, 0, 0]), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise CameraError(f"{source}: camera {name!r} has a non-numeric field: {e}") from None
        try:
            cams.append(make_camera(arrs["K"], arrs["R"], arrs["t"], dist=dist, name=name,
                                    width=d["width"], height=d["height"]))
        except CameraError as e:
            raise CameraError(f"{source}: {e}") from None
    return cams


def stack_cameras(cams: Sequence[Camera]):
    """Stack a list of cameras' arrays into one batched ``Camera`` (leading axis = view).
    All must share width and height (static fields)."""
    sizes = {(c.width, c.height) for c in cams}
    if len(sizes) != 1:
        raise CameraError(f"cameras have different image sizes {sorted(sizes)}; carve/fit need one size")
    w, h = sizes.pop()
    return Camera(jnp.stack([c.K for c in cams]), jnp.stack([c.dist for c in cams]),
                  jnp.stack([c.R for c in cams]), jnp.stack([c.t for c in cams]),
                  name=",".join(c.name for c in cams), width=w, height=h)


def save_cameras_json(path, cams, workspace=None):
    """Write ``cams`` (and an optional workspace ``{"center", "size"}``) as a capture's
    ``cameras.json``, atomically."""
    doc = {"units": "mm", "cameras": cameras_to_dicts(cams)}
    if workspace is not None:
        doc["workspace"] = workspace
    write_json_atomic(path, doc)
