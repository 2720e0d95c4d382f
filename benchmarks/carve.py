"""Benchmark: octree carving vs its peers, and the distance field's build time.

    python benchmarks/carve.py [--levels 6 7 8 9] [--poses paper-mp10 fist spread] [--repeat 30]

On simulated 4-view 640x480 captures (the paper's real rig) of a few poses, for each level:
median time (after warm-up; compile time reported apart) of

* ``octree``  - :func:`jaxhand.carve.carve`, end to end from the masks (summed-area tables,
                checks, the jitted core, the overflow check);
* ``dense``   - :func:`jaxhand.carve.carve_dense`, every finest voxel tested (JAX);
* ``numpy``   - :func:`jaxhand.carve.carve_numpy`, the same dense carve in NumPy;
* ``open3d``  - ``VoxelGrid.carve_silhouette`` when open3d is installed (optional extra);

their ratios to the octree, the voxel counts, whether the octree equals the dense carve,
and :func:`jaxhand.field.build_field`'s time. Peers too slow for a level are skipped and
say so. Timings on a shared machine are noisy: the minimum is printed beside the median.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from jaxhand.camera import WORKSPACE_SIZE_MM, rig  # noqa: E402
from jaxhand.carve import carve, carve_dense, carve_numpy  # noqa: E402
from jaxhand.field import build_field  # noqa: E402

TARGETS_MS = {7: 2.0, 8: 5.0}
FIELD_TARGET_MS = {7: 10.0}


def _time(fn, repeat, warmup=2):
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        fn()
    ts, cpu = [], []
    for _ in range(repeat):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    med = statistics.median(ts)
    # CPU time of this process (all its threads): on a shared machine it counts the work
    # done, not the time spent waiting for a core.
    return {"median_ms": 1e3 * med, "min_ms": 1e3 * min(ts), "cpu_ms": 1e3 * statistics.median(cpu),
            "compile_ms": 1e3 * max(first - med, 0.0)}


def _masks(poses, cams):
    try:
        from jaxhand import sim
        from jaxhand.hand import default_hand
    except ImportError:  # the analytic stand-ins of the tests
        sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
        from test_carve import scene

        return {name: scene(name).render(cams) for name in ("open", "curled", "spread")}
    model = default_hand()
    return {p: sim.render_silhouettes(model, sim.named_pose(p), cams) for p in poses}


def _open3d_carver(cams, level, size=WORKSPACE_SIZE_MM):
    try:
        import open3d as o3d
    except Exception:
        return None
    n = 2 ** level

    def run(masks):
        grid = o3d.geometry.VoxelGrid.create_dense(origin=np.full(3, -size / 2), color=np.zeros(3),
                                                   voxel_size=size / n, width=size, height=size, depth=size)
        for cam, m in zip(cams, masks):
            p = o3d.camera.PinholeCameraParameters()
            K = np.asarray(cam.K, np.float64)
            p.intrinsic = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            ext = np.eye(4)
            ext[:3, :3] = np.asarray(cam.R, np.float64)
            ext[:3, 3] = np.asarray(cam.t, np.float64)
            p.extrinsic = ext
            grid.carve_silhouette(o3d.geometry.Image((m > 0).astype(np.float32)), p, keep_voxels_outside_image=False)
        return grid

    return run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=int, nargs="+", default=[6, 7, 8, 9])
    ap.add_argument("--poses", nargs="+", default=["paper-mp10", "fist", "spread"])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--dense-max-level", type=int, default=8)
    ap.add_argument("--numpy-max-level", type=int, default=7)
    a = ap.parse_args(argv)

    cams = rig("4view")
    all_masks = _masks(a.poses, cams)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}; 4 views 640x480; poses {list(all_masks)}")
    print("times in ms: median over the poses of each pose's median (min in brackets); cpu: the octree's "
          "process CPU time; compile apart\n")
    head = (f"{'level':>5} {'voxel':>6} {'occupied':>9} {'octree':>15} {'cpu':>6} {'compile':>8} {'dense':>15} {'numpy':>15} "
            f"{'open3d':>10} {'x dense':>8} {'x numpy':>8} {'x o3d':>6} {'equal':>6} {'field':>13}")
    print(head)
    print("-" * len(head))
    summary = []
    for L in a.levels:
        rows = {k: [] for k in ("oct", "dense", "numpy", "o3d", "field")}
        occupied, equal, compile_ms = [], [], []
        o3d_run = _open3d_carver(cams, L)
        for i, (name, m) in enumerate(all_masks.items()):
            t0 = time.perf_counter()
            vm = carve(m, cams, level=L)
            first = 1e3 * (time.perf_counter() - t0)
            r = _time(lambda: carve(m, cams, level=L), a.repeat)
            rows["oct"].append(r)
            if i == 0:
                compile_ms.append(first - r["median_ms"])
            occupied.append(vm.n_occupied)
            rows["field"].append(_time(lambda: jax.block_until_ready(build_field(vm).sdf), max(10, a.repeat // 2)))
            if L <= a.dense_max_level:
                reps = a.repeat if L <= 7 else 3
                d = carve_dense(m, cams, level=L)
                rows["dense"].append(_time(lambda: jax.block_until_ready(carve_dense(m, cams, level=L)), reps))
                equal.append(bool(np.array_equal(np.asarray(d), vm.occupancy())))
            if L <= a.numpy_max_level:
                rows["numpy"].append(_time(lambda: carve_numpy(m, cams, level=L), max(3, a.repeat // 10), warmup=1))
            if o3d_run is not None and L <= 7:
                rows["o3d"].append(_time(lambda: o3d_run(m), 3, warmup=1))

        med = lambda k: statistics.median(x["median_ms"] for x in rows[k]) if rows[k] else None
        mn = lambda k: min(x["min_ms"] for x in rows[k]) if rows[k] else None
        cell = lambda k: f"{med(k):8.2f} ({mn(k):5.2f})" if rows[k] else f"{'skipped':>15}"
        ratio = lambda k: f"{med(k) / med('oct'):8.1f}" if rows[k] else f"{'-':>8}"
        eq = ("yes" if all(equal) else "NO") if equal else "-"
        o3d = f"{med('o3d'):10.1f}" if rows["o3d"] else f"{'n/a':>10}"
        ro3d = f"{med('o3d') / med('oct'):6.0f}" if rows["o3d"] else f"{'-':>6}"
        cpu = statistics.median(x["cpu_ms"] for x in rows["oct"])
        print(f"{L:>5} {WORKSPACE_SIZE_MM / 2 ** L:>4g}mm {int(statistics.median(occupied)):>9} {cell('oct')} {cpu:6.2f} "
              f"{statistics.median(compile_ms):8.0f} {cell('dense')} {cell('numpy')} {o3d} {ratio('dense')} "
              f"{ratio('numpy')} {ro3d} {eq:>6} {med('field'):6.2f} ({mn('field'):4.2f})")
        summary.append((L, med("oct"), mn("oct"), med("field"), cpu))
    print()
    if _open3d_carver(cams, 6) is None:
        print("open3d: not installed (optional extra; it needs Debian's libusb-1.0-0) - skipped")
    print("dense / numpy peers: skipped above --dense-max-level / --numpy-max-level (8**L voxels)")
    for L, med_ms, min_ms, field_ms, cpu in summary:
        if L in TARGETS_MS:
            ok = "met" if med_ms <= TARGETS_MS[L] else "NOT met"
            print(f"target level {L} carve <= {TARGETS_MS[L]:g} ms: {ok} (median {med_ms:.2f} ms, min {min_ms:.2f} ms, "
                  f"cpu {cpu:.2f} ms)")
        if L in FIELD_TARGET_MS:
            ok = "met" if field_ms <= FIELD_TARGET_MS[L] else "NOT met"
            print(f"target level {L} field build <= {FIELD_TARGET_MS[L]:g} ms: {ok} (median {field_ms:.2f} ms)")


if __name__ == "__main__":
    main()
