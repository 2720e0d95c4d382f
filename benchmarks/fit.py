"""Fitting benchmark: the paper's experiment and random natural poses, both methods, with
scipy.optimize.least_squares as a peer of `lm` on the same residuals.

    python benchmarks/fit.py                 # 4 views, levels 7 and 8, 50 random poses
    python benchmarks/fit.py --n 10 --levels 7

Times are medians after a warm-up (compile time reported apart), on this machine's CPU.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand import rig
from jaxhand.carve import carve
from jaxhand.field import build_field
from jaxhand.files import write_json_atomic
from jaxhand.fit import FitSettings, LMSettings, PaperSettings, fit_frame, make_coverage, pose_errors
from jaxhand.fit.lm import solve
from jaxhand.fit.pose import FINGER_SLICE, free_dofs
from jaxhand.fit.objective import residual_args, residuals
from jaxhand.hand import DOF_INDEX, default_hand
from jaxhand.sim import base_pose, named_pose, random_poses, render_silhouettes


def paper_experiment(model, cams, levels, iters=20):
    truth = named_pose("paper-mp10")
    masks = render_silhouettes(model, truth, cams)
    i = DOF_INDEX["index_mp_flex"]
    print(f"\n== The paper's experiment: pose paper-mp10 (index MP 10 deg), flat start, {iters} iterations ==")
    out = {}
    for L in levels:
        for method in ("paper", "lm"):
            fs = FitSettings(method=method, level=L, paper=PaperSettings(max_iter=iters),
                             lm=LMSettings(max_steps=iters, starts=(0.0,), refine=()))
            fit_frame(masks, cams, base_pose(), fs, model=model)  # warm-up
            res, _ = fit_frame(masks, cams, base_pose(), fs, model=model)
            err = np.abs(np.degrees(np.asarray(res.trace_pose)[:, i] - truth[i]))
            mean = pose_errors(np.asarray(res.trace_pose), truth)["mean_deg"]
            out[f"L{L}_{method}"] = {"index_mp_err_deg": err.tolist(), "mean_err_deg": np.asarray(mean).tolist(),
                                     "inside_rate": np.asarray(res.trace_inside).tolist(), "fit_ms": res.time_ms["fit"]}
            print(f"L{L} {method:5s} index-MP error per iteration (deg): "
                  + " ".join(f"{e:.1f}" for e in err[:: max(1, iters // 10)]) + f"  -> final {err[-1]:.2f}")
            print(f"L{L} {method:5s} inside rate per iteration:         "
                  + " ".join(f"{r:.3f}" for r in np.asarray(res.trace_inside)[:: max(1, iters // 10)])
                  + f"  | mean error {float(mean[-1]):.2f} deg, fit {res.time_ms['fit']:.1f} ms")
        # iterations lm needs to reach paper's 20-iteration index-MP accuracy
        ep = out[f"L{L}_paper"]["index_mp_err_deg"][-1]
        el = np.asarray(out[f"L{L}_lm"]["index_mp_err_deg"])
        k = int(np.argmax(el <= ep)) if np.any(el <= ep) else None
        print(f"L{L}: lm reaches the paper method's {iters}-iteration index-MP error ({ep:.2f} deg) "
              f"after {k} iteration(s)" if k is not None else f"L{L}: lm never reaches {ep:.2f} deg")
    return out


#: Smaller searches than the default (objective 'full'): what a frame costs and loses.
SEARCHES = {
    "lm-norefine": LMSettings(refine=()),
    "lm-4starts": LMSettings(starts=((0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)), start_steps=6,
                             max_steps=15, refine=()),
    "lm-1start": LMSettings(starts=((0.0, 0.0),), max_steps=20, refine=()),
}


def random_study(model, cams, level, n, seed=0, forearm=False, presets=None, title="", near=None):
    P = random_poses(n, seed=seed, spread=0.5)
    print(f"\n== {n} random natural poses (spread 0.5), flat start at the known base, level {level}"
          + (", the silhouettes hold a forearm" if forearm else "") + title + " ==")
    rows = {}
    if presets is None:
        methods = ("lm",) if forearm else ("paper", "lm")
        presets = {m: FitSettings(method=m, level=level) for m in methods}
        if near:  # the same fits with another field_near, beside the default in this process
            presets.update({f"{m}-near{near}": FitSettings(method=m, level=level, field_near=near) for m in methods})
    for method, fs in presets.items():
        m0 = render_silhouettes(model, P[0], cams, forearm=forearm)
        t0 = time.perf_counter()
        fit_frame(m0, cams, base_pose(), fs, model=model)
        compile_s = time.perf_counter() - t0
        errs, tips, ins, its, times = [], [], [], [], []
        for truth in P:
            t0 = time.perf_counter()
            masks = render_silhouettes(model, truth, cams, forearm=forearm)
            t_sil = (time.perf_counter() - t0) * 1000
            res, _ = fit_frame(masks, cams, base_pose(), fs, model=model, time_silhouettes_ms=t_sil)
            e = pose_errors(np.asarray(res.pose), truth, model)
            errs.append(e["per_dof_deg"]); tips.append(float(e["tip_mm"]))
            ins.append(float(res.inside_rate)); its.append(int(res.iterations)); times.append(res.time_ms)
        E = np.concatenate(errs)
        med = {k: float(np.median([t[k] for t in times])) for k in times[0]}
        rows[method] = {"mean_deg": float(E.mean()), "p95_deg": float(np.percentile(E, 95)),
                        "max_deg": float(E.max()), "tip_mm": float(np.mean(tips)),
                        "inside": float(np.mean(ins)), "iterations": float(np.median(its)),
                        "median_ms": med, "compile_s": compile_s}
    hdr = f"{'method':14s} {'mean':>6s} {'p95':>6s} {'max':>6s} {'tip mm':>7s} {'inside':>7s} {'iters':>6s} " \
          f"{'render':>7s} {'carve':>7s} {'field':>7s} {'fit':>8s} {'frame':>8s} {'compile':>8s}"
    print(hdr)
    for k, r in rows.items():
        t = r["median_ms"]
        print(f"{k:14s} {r['mean_deg']:6.2f} {r['p95_deg']:6.2f} {r['max_deg']:6.1f} {r['tip_mm']:7.2f} "
              f"{r['inside']:7.3f} {r['iterations']:6.0f} {t['silhouettes']:7.1f} {t['carve']:7.1f} "
              f"{t['field']:7.1f} {t['fit']:8.1f} {t['carve'] + t['field'] + t['fit']:8.1f} {r['compile_s']:7.1f}s")
    print("(errors in degrees over the 25 finger DOFs; times: median ms per frame; frame = carve + field + fit)")
    return rows


def scipy_peer(model, cams, level, n, seed=0, steps=30):
    """optimistix LM vs scipy.optimize.least_squares on the same residuals and Jacobian
    (objective 'full' with one start, the same static assignment rule), same starts."""
    from scipy.optimize import least_squares

    P = random_poses(n, seed=seed + 1, spread=0.5)
    s = LMSettings(starts=(0.0,), max_steps=steps)
    free = free_dofs(True)
    print(f"\n== lm (optimistix, jitted scan, one start, {steps} steps) vs scipy.optimize.least_squares ('lm'), "
          f"same residuals, level {level} ==")
    rows = []
    for k, truth in enumerate(P):
        masks = render_silhouettes(model, truth, cams)
        vm = carve(masks, cams, level=level)
        field = build_field(vm)
        cov = make_coverage(masks, cams)
        p0 = jnp.asarray(base_pose())
        args = residual_args(model, field, p0, p0, cov, s)
        kw = dict(free=free, objective="full", forearm=s.forearm, out_rows=s.out_rows)
        res_fn = jax.jit(lambda x: residuals(x, args, **kw))
        jac_fn = jax.jit(jax.jacfwd(lambda x: residuals(x, args, **kw)))
        ox = jax.jit(lambda p: solve(model, field, p, p, cov, s, s.max_steps)[0])
        x0 = np.asarray(p0[FINGER_SLICE], np.float64)
        res_fn(jnp.asarray(x0, jnp.float32)); jac_fn(jnp.asarray(x0, jnp.float32)); ox(p0).block_until_ready()
        t0 = time.perf_counter()
        po = ox(p0).block_until_ready()
        t_ox = (time.perf_counter() - t0) * 1000
        t0 = time.perf_counter()
        sp = least_squares(lambda x: np.asarray(res_fn(jnp.asarray(x, jnp.float32)), np.float64), x0,
                           jac=lambda x: np.asarray(jac_fn(jnp.asarray(x, jnp.float32)), np.float64),
                           method="lm", max_nfev=200)
        t_sp = (time.perf_counter() - t0) * 1000
        c_ox = 0.5 * float(jnp.sum(res_fn(po[FINGER_SLICE]) ** 2))
        c_sp = 0.5 * float(np.sum(sp.fun ** 2))
        e_ox = float(pose_errors(np.asarray(po), truth)["mean_deg"])
        ps = np.asarray(p0).copy(); ps[FINGER_SLICE] = sp.x
        e_sp = float(pose_errors(ps, truth)["mean_deg"])
        rows.append((t_ox, t_sp, c_ox, c_sp, e_ox, e_sp, sp.nfev))
        print(f"pose {k}: optimistix {t_ox:7.1f} ms cost {c_ox:8.1f} err {e_ox:5.2f} deg | "
              f"scipy {t_sp:7.1f} ms cost {c_sp:8.1f} err {e_sp:5.2f} deg ({sp.nfev} evals)")
    r = np.asarray(rows)
    print(f"median: optimistix {np.median(r[:, 0]):.1f} ms, scipy {np.median(r[:, 1]):.1f} ms "
          f"(ratio scipy/optimistix {np.median(r[:, 1] / r[:, 0]):.2f}); mean error {r[:, 4].mean():.2f} vs {r[:, 5].mean():.2f} deg")
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=50, help="random poses")
    ap.add_argument("--levels", default="7,8")
    ap.add_argument("--peer-n", type=int, default=5, help="poses of the scipy comparison (0: skip it)")
    ap.add_argument("--peer-steps", type=int, default=30, help="optimistix's step cap in the scipy comparison")
    ap.add_argument("--forearm-n", type=int, default=10, help="random poses whose silhouettes hold a forearm")
    ap.add_argument("--search-n", type=int, default=12,
                    help="random poses for the smaller-search rows (0: skip them)")
    ap.add_argument("--field-near", type=int, default=None,
                    help="also fit the random poses with this FitSettings.field_near (e.g. 192: level 8 on one grid)")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    a = ap.parse_args()
    levels = [int(x) for x in a.levels.split(",")]
    model, cams = default_hand(), rig("4view")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; 4 views 640x480; hand {model.n_verts} vertices")
    out = {"paper_experiment": paper_experiment(model, cams, levels)}
    out["random"] = {L: random_study(model, cams, L, a.n, near=a.field_near) for L in levels[:1]}
    if a.forearm_n:
        out["random_forearm"] = random_study(model, cams, levels[0], a.forearm_n, forearm=True, near=a.field_near)
    if a.search_n:
        out["searches"] = random_study(
            model, cams, levels[0], a.search_n, title=", smaller searches than the default",
            presets={"lm": FitSettings(level=levels[0]),
                     **{k: FitSettings(level=levels[0], lm=v) for k, v in SEARCHES.items()}})
    if a.peer_n:
        out["scipy_peer"] = scipy_peer(model, cams, levels[0], a.peer_n, steps=a.peer_steps)
    if a.out:
        write_json_atomic(a.out, json.loads(json.dumps(out, default=float)))


if __name__ == "__main__":
    main()
