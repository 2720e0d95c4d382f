"""Tests of jaxhand.carve: the octree equals the dense reference, is conservative, reports
bad input, and compiles once per static shape.

Masks come from analytic hand-like shapes (unions of capsules and ellipsoids, rasterised
exactly per pixel by a ray test) through the rig cameras; ``scene(name)`` is the one place
to change to use the hand simulator instead, and the ``sim`` tests use it when present.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))  # test_field.py imports the scene helpers

import jax  # noqa: E402

from jaxhand import carve as C  # noqa: E402
from jaxhand.camera import make_camera, rig  # noqa: E402
from jaxhand.errors import CarveError, SilhouetteError  # noqa: E402


# --------------------------------------------------------------------------- analytic scenes


class Shape:
    """A union of capsules ``(a (3,), b (3,), r)`` and ellipsoids ``(c (3,), A (3, 3))``
    (points ``c + A @ s`` for unit ``s``), in world mm."""

    def __init__(self, capsules=(), ellipsoids=()):
        self.capsules = [(np.asarray(a, float), np.asarray(b, float), float(r)) for a, b, r in capsules]
        self.ellipsoids = [(np.asarray(c, float), np.asarray(A, float)) for c, A in ellipsoids]

    def transformed(self, R, t):
        R, t = np.asarray(R, float), np.asarray(t, float)
        return Shape([(R @ a + t, R @ b + t, r) for a, b, r in self.capsules],
                     [(R @ c + t, R @ A) for c, A in self.ellipsoids])

    def hits(self, o, d):
        """Rays from ``o (3,)`` along unit ``d (M, 3)``: bool (M,) whether each meets the shape."""
        hit = np.zeros(len(d), bool)
        for a, b, r in self.capsules:
            e, w = b - a, a - o
            ed, wd = d @ e, d @ w
            A = e @ e - ed ** 2
            B = w @ e - wd * ed
            Cc = w @ w - wd ** 2
            s = np.clip(-B / np.maximum(A, 1e-12), 0.0, 1.0)
            hit |= A * s * s + 2 * B * s + Cc <= r * r
        for c, M in self.ellipsoids:
            Mi = np.linalg.inv(M)
            o2, d2 = Mi @ (o - c), d @ Mi.T
            dd = np.einsum("ij,ij->i", d2, d2)
            od = d2 @ o2
            hit |= o2 @ o2 - od ** 2 / dd <= 1.0
        return hit

    def surface_points(self, n=4000, seed=0):
        """About ``n`` points on the surfaces of all primitives (inside the union)."""
        rng = np.random.default_rng(seed)
        prims = len(self.capsules) + len(self.ellipsoids)
        k = max(n // prims, 16)
        pts = []
        for a, b, r in self.capsules:
            s = rng.normal(size=(k, 3))
            s /= np.linalg.norm(s, axis=1, keepdims=True)
            pts.append(a + rng.random((k, 1)) * (b - a) + r * s)  # a point on the swept sphere
        for c, M in self.ellipsoids:
            s = rng.normal(size=(k, 3))
            s /= np.linalg.norm(s, axis=1, keepdims=True)
            pts.append(c + s @ M.T)
        return np.concatenate(pts)

    def render(self, cams):
        """Exact masks ``(N, H, W)`` uint8 {0, 255}: a pixel is hand iff the ray through its
        centre meets the shape (distortion undone with OpenCV)."""
        import cv2

        out = []
        for cam in cams:
            K, dist, R, t = (np.asarray(a, np.float64) for a in (cam.K, cam.dist, cam.R, cam.t))
            vv, uu = np.mgrid[0:cam.height, 0:cam.width]
            uv = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64)[:, None, :]
            xy = cv2.undistortPoints(uv, K, dist).reshape(-1, 2)
            d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ R  # camera -> world directions
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = -R.T @ t
            out.append(np.where(self.hits(o, d), 255, 0).astype(np.uint8).reshape(cam.height, cam.width))
        return np.stack(out)


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    th = np.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def hand_like(curl=0.0, spread=0.0):
    """A right-hand-sized shape (mm): palm ellipsoid at the origin (palm toward -Y, fingers
    toward +Z), four two-segment fingers and a thumb; ``curl`` (0..1) bends the fingers
    toward the palm, ``spread`` (deg) fans them."""
    caps = []
    xs = [-27.0, -9.0, 9.0, 27.0]
    lengths = [62.0, 72.0, 68.0, 54.0]
    radii = [8.0, 8.5, 8.0, 7.0]
    for i, (x, L, r) in enumerate(zip(xs, lengths, radii)):
        fan = np.radians(spread * (i - 1.5) / 1.5)
        base = np.array([x, 0.0, 45.0])
        d1 = np.array([np.sin(fan), 0.0, np.cos(fan)])
        k = base + 0.55 * L * d1
        bend = np.radians(100.0 * curl)
        d2 = np.array([np.sin(fan) * np.cos(bend), -np.sin(bend), np.cos(fan) * np.cos(bend)])
        caps += [(base, k, r), (k, k + 0.5 * L * d2, r * 0.9)]
    tb = np.array([34.0, -6.0, -15.0])
    tk = tb + np.array([28.0, -14.0, 22.0])
    caps += [(tb, tk, 10.0), (tk, tk + np.array([10.0, -8.0 - 10 * curl, 24.0]), 8.5)]
    ell = [((0.0, 0.0, 5.0), np.diag([44.0, 15.0, 48.0])), ((0.0, 0.0, -48.0), np.diag([28.0, 20.0, 18.0]))]
    return Shape(caps, ell)


SCENES = {
    "open": lambda: hand_like(),
    "curled": lambda: hand_like(curl=0.8).transformed(_rot([1, 0.3, 0], 35), [10.0, -5.0, 8.0]),
    "spread": lambda: hand_like(spread=18.0).transformed(_rot([0.2, 0.1, 1], 60), [-12.0, 6.0, -10.0]),
    "blobs": lambda: Shape([((-40, 0, 0), (40, 10, 20), 18.0)], [((0, 0, -30), _rot([1, 1, 0], 30) @ np.diag([50, 25, 30]))]),
}


def scene(name):
    """The shape of a named scene (use ``shape.render(cams)`` and ``shape.surface_points()``).
    To move these tests onto the hand simulator, return an object with the same two methods."""
    return SCENES[name]()


_MASK_CACHE: dict = {}


def masks_for(name, rig_name="4view", **rig_kw):
    key = (name, rig_name, tuple(sorted(rig_kw.items())))
    if key not in _MASK_CACHE:
        cams = rig(rig_name, **rig_kw)
        _MASK_CACHE[key] = (cams, scene(name).render(cams))
    return _MASK_CACHE[key]
