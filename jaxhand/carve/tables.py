"""Summed-area tables of the masks, made on the host by OpenCV.

What it holds: :func:`summed_area_tables` (``cv2.integral``, ~0.05 ms a VGA mask, into a
64-byte aligned buffer that JAX reads without a copy) and
:func:`reused_summed_area_tables` (the same into per-thread buffers reused across calls).
What it does not hold: the look-ups in them (:mod:`jaxhand.carve.octant`) or mask checks
(:mod:`jaxhand.carve.checks`).
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

__all__ = ["summed_area_tables", "reused_summed_area_tables"]

_BUFFERS = threading.local()


def _aligned_empty(shape, dtype, align=64):
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.empty(n + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off:off + n].view(dtype).reshape(shape)


def _binary_u8(masks: np.ndarray, out=None) -> np.ndarray:
    if masks.dtype == np.bool_:
        return masks.view(np.uint8)
    if masks.dtype == np.uint8:
        # {0, 255} captures and arbitrary non-zero labels -> {0, 1} (SIMD, ~15 us a view)
        flat = masks.reshape(-1, masks.shape[-1])
        dst = None if out is None else out.reshape(flat.shape)
        return cv2.threshold(flat, 0, 1, cv2.THRESH_BINARY, dst=dst)[1].reshape(masks.shape)
    return (masks != 0).view(np.uint8)


def summed_area_tables(masks, *, out=None, scratch=None) -> np.ndarray:
    """Summed-area tables of binary masks: ``(..., H, W)`` (non-zero = hand) ->
    ``(..., H + 1, W + 1)`` int32 with ``S[y, x] = #hand pixels in rows < y, columns < x``.
    Made by ``cv2.integral`` into a 64-byte aligned buffer (``out`` to reuse one; ``scratch``
    a uint8 buffer of the masks' shape for the binarised masks)."""
    m = _binary_u8(np.ascontiguousarray(masks), scratch)
    lead, (H, W) = m.shape[:-2], m.shape[-2:]
    flat = m.reshape(-1, H, W)
    if out is None:
        out = _aligned_empty((*lead, H + 1, W + 1), np.int32)
    o = out.reshape(-1, H + 1, W + 1)
    for i in range(flat.shape[0]):
        cv2.integral(flat[i], sum=o[i], sdepth=cv2.CV_32S)
    return out


def reused_summed_area_tables(masks) -> np.ndarray:
    """:func:`summed_area_tables` into this thread's buffer for the masks' shape: a fresh
    5 MB buffer costs ~0.3 ms of page faults. The result is overwritten by the next call
    on the same thread and shape, so use it before then (:func:`jaxhand.carve.carve` waits
    for its result before it returns)."""
    key = masks.shape
    bufs = getattr(_BUFFERS, "d", None)
    if bufs is None:
        bufs = _BUFFERS.d = {}
    hit = bufs.get(key)
    if hit is None:
        if len(bufs) > 8:
            bufs.clear()
        hit = bufs[key] = (_aligned_empty((*key[:-2], key[-2] + 1, key[-1] + 1), np.int32),
                           np.empty(key, np.uint8))
    return summed_area_tables(masks, out=hit[0], scratch=hit[1])
