"""Geometry shared by every stage: rotation vectors, the SO(3) left Jacobian and the one
OpenCV lens-distortion formula.

What it holds: pure functions of arrays. The rotation functions come in the array library
their callers need (``jax.numpy`` inside jitted code, NumPy for I/O and set-up; the name
says which where both exist). :func:`distort` and :func:`distort_jacobian` are written
once with arithmetic only, so the same code runs on NumPy and JAX arrays: the camera
projection, the octree's corner projection and the bundle adjustment all call them.
What it does not hold: cameras (:mod:`jaxhand.camera`) or kinematics (:mod:`jaxhand.hand`).

Conventions: a rotation vector ``r`` is the axis times the angle (radians);
``R = exp([r]x)``. Distortion is OpenCV's ``(k1, k2, p1, p2, k3)`` acting on normalised
image coordinates ``(x, y) = (X / Z, Y / Z)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "rotvec_to_matrix", "matrix_to_rotvec", "matrix_to_rotvec_jax", "so3_left_jacobian",
    "skew", "rotation_about", "rotvecs_to_matrices_np", "distort", "distort_jacobian", "undistort",
]


# --------------------------------------------------------------------------- rotations


def skew(v):
    """The cross-product matrix ``[v]x`` (..., 3, 3) of vectors (..., 3) (NumPy or JAX,
    following ``v``)."""
    xp = jnp if isinstance(v, jax.Array) else np
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = xp.zeros_like(x)
    return xp.stack([xp.stack([zero, -z, y], -1), xp.stack([z, zero, -x], -1),
                     xp.stack([-y, x, zero], -1)], -2)


def rotvec_to_matrix(r):
    """Rotation vector (..., 3) -> matrix (..., 3, 3) (JAX); smooth (finite derivatives)
    at 0."""
    r = jnp.asarray(r)
    th2 = jnp.sum(r * r, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    Kx = skew(r)
    eye = jnp.eye(3, dtype=r.dtype)
    return eye + a[..., None, None] * Kx + b[..., None, None] * (Kx @ Kx)


def matrix_to_rotvec(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) (NumPy, float64; for I/O and set-up;
    exact near π too)."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    if th < 1e-8:
        return np.zeros(3)
    if np.pi - th < 1e-6:
        w, v = np.linalg.eigh((R + R.T) / 2)
        ax = v[:, np.argmax(w)]
        return ax * th
    ax = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(th))
    return ax * th


def matrix_to_rotvec_jax(R):
    """Rotation matrix (3, 3) -> rotation vector (3,), jittable; well-behaved for angles
    below π - ε (use :func:`matrix_to_rotvec` where a half turn can occur)."""
    c = jnp.clip((jnp.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    th = jnp.arccos(c)
    w = jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = jnp.sin(th)
    small = th < 1e-4
    scale = jnp.where(small, 0.5 + th * th / 12.0, th / (2.0 * jnp.where(small, 1.0, s)))
    return w * scale


def so3_left_jacobian(r):
    """SO(3) left Jacobian (..., 3, 3) of rotation vectors (..., 3) (JAX):
    ``exp([r + dr]x) ≈ exp([J_l(r) dr]x) exp([r]x)``, i.e. ``ω = J_l(r) ṙ``."""
    r = jnp.asarray(r)
    th2 = jnp.sum(r * r, axis=-1)[..., None, None]
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    b = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2s * th))
    K = skew(r)
    return jnp.eye(3, dtype=r.dtype) + a * K + b * (K @ K)


def rotation_about(axis, angle: float) -> np.ndarray:
    """The rotation (3, 3) (NumPy, float64) by ``angle`` radians about ``axis`` (any
    length > 0)."""
    axis = np.asarray(axis, dtype=np.float64)
    return rotvecs_to_matrices_np(axis / np.linalg.norm(axis) * float(angle))


def rotvecs_to_matrices_np(rvecs) -> np.ndarray:
    """Rotation vectors (..., 3) -> matrices (..., 3, 3) (NumPy, float64, vectorised)."""
    rvecs = np.asarray(rvecs, dtype=np.float64)
    th = np.linalg.norm(rvecs, axis=-1, keepdims=True)
    small = th < 1e-12
    Kx = skew(rvecs / np.where(small, 1.0, th))
    s, c = np.sin(th)[..., None], np.cos(th)[..., None]
    R = np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)
    return np.where(small[..., None], np.eye(3) + skew(rvecs), R)


# --------------------------------------------------------------------------- lens distortion


def _coeffs(dist):
    """``(k1, k2, p1, p2, k3)`` from a (..., 5) array or a sequence of five broadcastable
    values."""
    if isinstance(dist, (tuple, list)):
        return tuple(dist)
    return tuple(dist[..., i] for i in range(5))


def distort(x, y, dist):
    """OpenCV's lens distortion of normalised coordinates ``(x, y)``: returns ``(xd, yd)``.

    ``dist``: ``(k1, k2, p1, p2, k3)`` as a (..., 5) array broadcasting against ``x``, or a
    sequence of five values. Arithmetic only: NumPy in, NumPy out; JAX in, JAX out."""
    k1, k2, p1, p2, k3 = _coeffs(dist)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def distort_jacobian(x, y, dist):
    """The Jacobian of :func:`distort` with respect to ``(x, y)``: ``(j11, j12, j22)``
    (it is symmetric: ``j21 = j12``). Same array rules as :func:`distort`."""
    k1, k2, p1, p2, k3 = _coeffs(dist)
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    j11 = radial + 2.0 * xx * drad + 2.0 * p1 * y + 6.0 * p2 * x
    j12 = 2.0 * xy * drad + 2.0 * p1 * x + 2.0 * p2 * y
    j22 = radial + 2.0 * yy * drad + 6.0 * p1 * y + 2.0 * p2 * x
    return j11, j12, j22


def undistort(xd, yd, dist, *, iters: int = 20, tol: float = 1e-13, jacobian: bool = False):
    """Invert :func:`distort` by Newton's method (NumPy, float64) from the distorted point
    as the first guess; accurate to ``tol`` where the model is invertible (a few steps for
    ordinary lenses). Returns ``(x, y)``, with ``jacobian`` also ``(j11, j12, j22)`` of
    the distortion at the solution."""
    coeffs = tuple(float(v) for v in np.ravel(dist)[:5])
    x, y = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    for _ in range(iters):
        u, v = distort(x, y, coeffs)
        rx, ry = u - xd, v - yd
        if max(np.abs(rx).max(initial=0), np.abs(ry).max(initial=0)) < tol:
            break
        j11, j12, j22 = distort_jacobian(x, y, coeffs)
        det = j11 * j22 - j12 * j12
        x -= (j22 * rx - j12 * ry) / det
        y -= (-j12 * rx + j11 * ry) / det
    if jacobian:
        return x, y, distort_jacobian(x, y, coeffs)
    return x, y
