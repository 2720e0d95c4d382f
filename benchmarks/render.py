"""Silhouette render benchmark: jaxhand's exact scanline fill vs an OpenCV per-triangle
fill (cv2.fillConvexPoly in a loop) on the same projected mesh, 4 views at 640x480.

    python benchmarks/render.py
"""

import time

import cv2
import numpy as np

from jaxhand import rig
from jaxhand.hand import default_hand
from jaxhand.render import posed_vertices, project_mesh, rasterize, render_silhouettes
from jaxhand.sim import POSE_NAMES, named_pose


def median_ms(f, n=20):
    f()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter(); f(); ts.append((time.perf_counter() - t0) * 1000)
    return float(np.median(ts))


def cv2_fill(uv, faces, w, h):
    m = np.zeros((h, w), np.uint8)
    pts = np.round(uv[faces] * 16).astype(np.int32)
    for p in pts:
        cv2.fillConvexPoly(m, p, 255, lineType=cv2.LINE_8, shift=4)
    return m


def main():
    model, cams = default_hand(), rig("4view")
    print(f"hand: {model.n_verts} vertices, {len(model.faces)} faces; 4 views 640x480")
    print(f"{'pose':12s} {'render (ms)':>12s} {'raster only':>12s} {'cv2 loop':>10s} {'ratio':>6s} {'IoU vs cv2':>10s}")
    for name in POSE_NAMES:
        p = named_pose(name)
        t_full = median_ms(lambda: render_silhouettes(model, p, cams))
        uv, _ = project_mesh(posed_vertices(model, p), cams)
        t_r = median_ms(lambda: [rasterize(uv[i], model.faces, 640, 480) for i in range(4)])
        t_c = median_ms(lambda: [cv2_fill(uv[i], model.faces, 640, 480) for i in range(4)], n=5)
        a = rasterize(uv[0], model.faces, 640, 480) > 0
        b = cv2_fill(uv[0], model.faces, 640, 480) > 0
        iou = (a & b).sum() / (a | b).sum()
        print(f"{name:12s} {t_full:12.2f} {t_r:12.2f} {t_c:10.2f} {t_c / t_r:6.1f} {iou:10.4f}")


if __name__ == "__main__":
    main()
