"""Speed benchmark: the per-stage figures of the speed issue, each beside its target and its
before figure, from one process on the built-in default scene (paper-mp10, the paper's
4-view rig, level 7, the default settings).

    python benchmarks/speed.py                 # 30 repeats of the short stages, 5 of the frame
    python benchmarks/speed.py --repeat 100 --frames 10 --json runs/speed.json

Measured here (median after a warm-up; the warm-up, i.e. tracing + compilation or loading
from the cache, is reported apart in the last column):

* carve at level 7 (``jaxhand.carve.carve``), 4 views, silhouettes given;
* the distance field at level 7 and 8 (``jaxhand.field.build_field``, centred on the hand; level 8's
  default holds 128 cells at 2 mm and the crop at 4 mm), alternated with level 8 on one grid (``near=192``);
* one residual-and-Jacobian evaluation of the ``lm`` objective (the jitted
  ``residuals_and_jacobian``) and one LM step: the compiled solve (``solve_jit``) run for
  ``1`` and ``1 + K`` steps from the same start, ``(t(1 + K) - t(1)) / K``;
* the default cold frame (``fit_frame``: view check, carve, field, coverage, fit, quality), from the
  base pose, its own time breakdown beside, and a located frame (no start: the global
  initialisation finds the hand, as for a capture); each beside its peer on one thread
  (``jaxhand.parallel.threads(1)``), the two alternated run by run;
* a tracked frame's work on a motion (``jaxhand.sim.sequence_poses``): its voxel stage
  (the tracker's own preparation: carve, field, coverage with the warm margin) and its
  warm-started fit from the previous frame's pose (``jaxhand.fit.track.lm_settings``), and
  their sum, which the 60 frames/s target bounds (16.7 ms) when the two share the CPU;
* the first-run and second-run wall time of the README command are
  ``benchmarks/startup.py``'s, tracking frames/s ``benchmarks/track.py``'s.

Peers are run in the same process: the dense carve (``jaxhand.carve.dense``'s reference)
beside the octree, and the frames on one thread beside the default thread count.
Times on a shared machine are noisy: compare figures of one run only.
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.carve import carve
from jaxhand.carve.dense import carve_dense
from jaxhand.field import build_field
from jaxhand.fit import FitSettings, fit_frame, make_coverage
from jaxhand.fit.api import hand_centre
from jaxhand.fit.lm import curl_start, fit_lm, solve_jit, solve_length
from jaxhand.fit.objective import residual_args, residuals_and_jacobian
from jaxhand.fit.pose import free_dofs
from jaxhand.fit.track import TrackSettings, prepare_frame, lm_settings
from jaxhand.parallel import threads, workers
from jaxhand.poses import sequence_poses
from jaxhand.sim import base_pose, default_scene, render_silhouettes

#: target (ms), the issue's before figure
TARGETS = {
    "carve L7": (2.0, "2.55"),
    "dense carve L7 (peer)": (None, "-"),
    "field L7": (3.0, "-"),
    "field L8": (15.0, "77"),
    "field L8, one grid (peer)": (None, "77"),
    "residuals + Jacobian": (None, "1.4"),
    "LM step": (0.6, "2.2"),
    "cold frame (fit_frame)": (50.0, "264"),
    "cold frame, 1 thread (peer)": (None, "264"),
    "located frame (no start)": (None, "-"),
    "located frame, 1 thread (peer)": (None, "-"),
    "tracked frame: voxel stage": (None, "13"),
    "tracked frame: fit (warm)": (None, "32.4"),
    "tracked frame: both": (1000.0 / 60.0, "45.9"),
}


def _ms(fn):
    """Milliseconds of one call of ``fn``, blocked until its result is ready."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return 1e3 * (time.perf_counter() - t0)


def _alternated(fns, repeat):
    """Per function of ``fns``: (first call ms: the warm-up with its compile, median ms of
    ``repeat`` calls after it), their runs alternated (a slow spell of a shared machine
    then falls on every one)."""
    firsts = [_ms(f) for f in fns]
    ts = [[] for _ in fns]
    for _ in range(repeat):
        for f, out in zip(fns, ts):
            out.append(_ms(f))
    return [(first, float(np.median(t))) for first, t in zip(firsts, ts)]


def _timed(fn, repeat):
    """:func:`_alternated` of one function."""
    return _alternated([fn], repeat)[0]


def _one_thread(fn):
    def run():
        with threads(1):
            return fn()
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=30, help="repeats of the short stages")
    ap.add_argument("--frames", type=int, default=5, help="repeats of the cold frame")
    ap.add_argument("--steps", type=int, default=20, help="K: the LM steps timed beyond the first")
    ap.add_argument("--json", default=None, help="also write the figures here")
    a = ap.parse_args(argv)

    model, cams, pose = default_scene()
    masks = render_silhouettes(model, pose, cams)
    fs = FitSettings()
    rows = {}
    rows["carve L7"] = _timed(lambda: carve(masks, cams, level=7).colours, a.repeat)
    rows["dense carve L7 (peer)"] = _timed(lambda: carve_dense(masks, cams, level=7), max(3, a.repeat // 5))
    vm7, vm8 = carve(masks, cams, level=7), carve(masks, cams, level=8)
    p0 = jnp.asarray(base_pose())
    c = hand_centre(model, p0)
    rows["field L7"] = _timed(lambda: build_field(vm7, level=7, center=c).sdf, a.repeat)
    l8 = _alternated([lambda: build_field(vm8, center=c).sdf,
                      lambda: build_field(vm8, center=c, near=192).sdf], a.repeat)
    rows["field L8"], rows["field L8, one grid (peer)"] = l8

    field = build_field(vm7, center=c)
    cov = make_coverage(masks, cams, fs.center)
    s = fs.lm
    free = free_dofs(s.freeze_wrist)
    start = curl_start(model, p0, tuple(s.starts)[2])  # a curled hypothesis: a real descent
    args = residual_args(model, field, start, p0, cov, s)
    x = start[jnp.asarray(free)]
    kw = dict(free=tuple(free), objective=s.objective, forearm=bool(s.forearm), out_rows=int(s.out_rows),
              sil_rows=int(s.sil_rows))
    rj = jax.jit(residuals_and_jacobian, static_argnames=tuple(kw))
    rows["residuals + Jacobian"] = _timed(lambda: rj(x, args, **kw), a.repeat)
    L = solve_length(s)
    k = min(a.steps, L - 1)

    def run(cap):
        return solve_jit(model, field, start, p0, cov, s, L, cap)

    f1, t1 = _timed(lambda: run(1), a.repeat)
    _, tk = _timed(lambda: run(1 + k), max(5, a.repeat // 3))
    i1, it = int(run(1)[3]), int(run(1 + k)[3])  # the steps each actually took
    rows["LM step"] = (f1, (tk - t1) / max(1, it - i1))

    last = {}

    def frame(start=base_pose, key="res"):
        res, _ = fit_frame(masks, cams, start(), fs, model=model)
        last[key] = res
        return res.pose

    rows["cold frame (fit_frame)"], rows["cold frame, 1 thread (peer)"] = _alternated(
        [frame, _one_thread(frame)], a.frames)
    located = lambda: frame(lambda: None, "located")  # noqa: E731
    rows["located frame (no start)"], rows["located frame, 1 thread (peer)"] = _alternated(
        [located, _one_thread(located)], a.frames)

    # A tracked frame: the frames of a motion, each prepared as the tracker does, each fitted
    # from the previous frame's pose (cycling through the motion).
    motion = sequence_poses(12)
    centre = hand_centre(model, jnp.asarray(motion[0]))
    seq = [(str(k), render_silhouettes(model, p, cams)) for k, p in enumerate(motion)]
    preps = [prepare_frame(item, cams, fs, centre) for item in seq]
    _, warm = lm_settings(fs, TrackSettings())
    nxt = itertools.cycle(range(1, len(seq)))
    rows["tracked frame: voxel stage"] = _timed(lambda: prepare_frame(seq[next(nxt)], cams, fs, centre).field.sdf,
                                                a.repeat)

    def warm_fit():
        k = next(nxt)
        return fit_lm(model, preps[k].field, motion[k - 1], warm, coverage=preps[k].cov).pose

    rows["tracked frame: fit (warm)"] = _timed(warm_fit, a.repeat)
    rows["tracked frame: both"] = tuple(x + y for x, y in zip(rows["tracked frame: voxel stage"],
                                                              rows["tracked frame: fit (warm)"]))

    print(f"jaxhand speed, default scene (paper-mp10, 4 views), level 7, {jax.default_backend()} "
          f"({jax.devices()[0].device_kind}); median of {a.repeat} (frame: {a.frames}) after a warm-up")
    print(f"  {'what':26s} {'target ms':>10s} {'before (issue)':>15s} {'measured ms':>12s} {'warm-up ms':>11s}")
    for name, (first, med) in rows.items():
        tgt, before = TARGETS[name]
        mark = "" if tgt is None else ("  met" if med <= tgt else "  missed")
        print(f"  {name:26s} {('<= %.3g' % tgt) if tgt else '':>10s} {before:>15s} {med:12.2f} {first:11.0f}{mark}")
    print(f"  LM step: {it - i1} steps timed beyond the baseline's {i1}")
    res = last["res"]
    br = ", ".join(f"{k} {v:.1f}" for k, v in res.time_ms.items() if k != "total")
    print(f"  the cold frame's own breakdown (ms, last run): {br}; {int(res.iterations)} LM iterations, "
          f"quality {res.quality.flag}")
    loc = last["located"]
    br = ", ".join(f"{k} {v:.1f}" for k, v in loc.time_ms.items() if k != "total")
    print(f"  the located frame's breakdown (ms, last run): {br}; quality {loc.quality.flag}")
    print(f"  threads: {workers()} (JAXHAND_THREADS); one thread against them in this run: cold frame "
          f"{rows['cold frame, 1 thread (peer)'][1] / rows['cold frame (fit_frame)'][1]:.2f}x, located frame "
          f"{rows['located frame, 1 thread (peer)'][1] / rows['located frame (no start)'][1]:.2f}x as long")
    ratio = rows["dense carve L7 (peer)"][1] / rows["carve L7"][1]
    print(f"  octree carve vs the dense reference in this run: {ratio:.1f}x faster")
    if a.json:
        from jaxhand.files import write_json_atomic
        write_json_atomic(a.json, {"rows": {k: {"median_ms": v[1], "warmup_ms": v[0], "target_ms": TARGETS[k][0]}
                                            for k, v in rows.items()},
                                   "frame_breakdown_ms": res.time_ms, "backend": jax.default_backend()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
