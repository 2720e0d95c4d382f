"""Sweep throughput: fitted frames per second end to end (simulate + carve + field + fit)
at level 7, 4 views, method lm, in chunks of 1, 8 and 64 frames, compile time apart.

    python benchmarks/sweep.py                        # lm (full objective), batches 1,8,64, 64 frames
    python benchmarks/sweep.py --objective paper --frames 32 --batches 1,8
    python benchmarks/sweep.py --json out/bench_sweep.json

Two measurements, both on warm (already compiled) programs:

1. **stages**: ms per frame of each stage, looped (one jitted call per frame; the fits in
   groups side by side on the CPU's threads, ``jaxhand.parallel``, beside the same loop on
   one thread) and batched
   (``carve_batch`` + batched field; ``jaxhand.fit.fit_batch``'s ``vmap`` of the fit over
   the chunk, sharded over the local devices), per chunk size; compile time of each
   program measured apart;
2. **sweep**: ``jaxhand.sweep.run_sweep`` rows per second (everything: simulation,
   errors, traces, the row log) on the same kind of grid, chunk 1 looped and chunks of
   8 / 64 looped (their frames side by side) and fully batched.

The ``auto`` policy of the sweeps (``jaxhand.sweep.choose_execution``) is set from these
numbers: the script prints whether batching pays on this backend.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxhand import sweep as sw
from jaxhand.camera import rig
from jaxhand.fit import FINGER_DOFS, LMSettings, make_coverage, needs_coverage
from jaxhand.hand import default_hand
from jaxhand.parallel import threads, workers
from jaxhand.sim import random_poses, render_silhouettes


def _ms(t0):
    return (time.perf_counter() - t0) * 1e3


def stages(model, cams, level, lm, frames, batches, rounds):
    """Per-frame ms of each stage, looped and batched, as medians over ``rounds`` rounds
    that interleave the modes (a shared machine's load drifts; interleaving keeps the
    comparison fair); compile seconds per program."""
    truth = random_poses(frames, seed=0, spread=0.5, model=model)
    starts = truth.copy()
    starts[:, list(FINGER_DOFS)] = 0.0
    render_silhouettes(model, truth[0], cams)  # compile
    t0 = time.perf_counter()
    masks = [render_silhouettes(model, p, cams) for p in truth]
    sim_ms = _ms(t0) / frames
    need_cov = needs_coverage("lm", lm)
    t0 = time.perf_counter()
    covs = [make_coverage(m, cams) if need_cov else None for m in masks]
    cov_ms = _ms(t0) / frames
    cfg = sw.SweepConfig(levels=(level,), views=("4view",))
    ms = sw.MethodSpec("lm", "lm", cfg.methods[0].paper, lm)
    key = ("lm", lm, level, len(cams))
    n_dev = len(jax.local_devices())
    batched = [B for B in batches if B > 1]
    chunks = {B: [list(range(i, i + B)) for i in range(0, frames - B + 1, B)] for B in batched}
    timer = sw.CompileTimer()  # a registry of its own: every program's compile time is measured here

    def carve(idx, mode, B=1):
        return sw.carve_frames([masks[i] for i in idx], cams, level, center=cfg.center, size=cfg.size, timer=timer,
                               views="4view", mode=mode, batch=B)

    def fit(fields, idx, mode, B=1, devices=1):
        return sw.fit_frames(ms, model, fields, list(range(len(idx))), [starts[i] for i in idx],
                             [covs[i] for i in idx], mode=mode, batch=B, n_devices=devices, timer=timer, key=key)

    # compile every program once
    comp = {}
    one = carve([0], "loop")
    assert not one.errors[0], one.errors[0]
    comp["carve+field (loop)"] = one.t_compile_ms[0] / 1e3
    comp["fit (loop)"] = fit(one.fields, [0], "loop")[0].t_compile_ms / 1e3
    for B in batched:
        c = chunks[B][0]
        cb = carve(c, "batch", B)
        comp[f"carve+field (batch {B})"] = cb.t_compile_ms[0] / 1e3
        before = timer.total_ms
        fit(cb.fields, c, "vmap", B, n_dev)
        comp[f"fit (vmap {B})"] = (timer.total_ms - before) / 1e3

    t = {"loop": ([], []), "loop1": ([], [])} | {B: ([], []) for B in batched}
    everything = list(range(frames))
    for _ in range(rounds):
        t0 = time.perf_counter()
        fields = carve(everything, "loop").fields
        t["loop"][0].append(_ms(t0) / frames)
        t0 = time.perf_counter()
        fit(fields, everything, "loop")
        t["loop"][1].append(_ms(t0) / frames)
        t["loop1"][0].append(t["loop"][0][-1])  # the carve loop is the same
        t0 = time.perf_counter()
        with threads(1):  # the peer: the frames and their hypotheses one after the other
            fit(fields, everything, "loop")
        t["loop1"][1].append(_ms(t0) / frames)
        for B in batched:
            n = sum(len(c) for c in chunks[B])
            tc = tf = 0.0
            for c in chunks[B]:
                t0 = time.perf_counter()
                fb = carve(c, "batch", B).fields
                tc += _ms(t0)
                t0 = time.perf_counter()
                fit(fb, c, "vmap", B, n_dev)
                tf += _ms(t0)
            t[B][0].append(tc / n)
            t[B][1].append(tf / n)
    med = lambda xs: float(np.median(xs))  # noqa: E731
    out = {"sim_ms": sim_ms, "coverage_ms": cov_ms, "compile_s": comp, "rounds": rounds}
    for mode, (tc, tf) in t.items():
        c, f = med(tc), med(tf)
        fps = 1e3 / (sim_ms + cov_ms + c + f)
        out[str(mode)] = {"carve_field_ms": c, "fit_ms": f, "fps": fps}
        label = {"loop": f"loop ({workers()} thr)", "loop1": "loop (1 thr)"}.get(mode) or f"batch {mode:4d}   "
        print(f"  {label}: carve+field {c:7.2f} ms/frame   fit {f:8.2f} ms/frame   -> {fps:6.2f} fitted frames/s",
              flush=True)
    print(f"  (simulation {sim_ms:.1f} ms/frame, coverage data {cov_ms:.1f} ms/frame, in every mode)")
    return out


def sweep_rate(level, lm, frames, batch, carve, fit, tmp):
    """``run_sweep`` rows per second (warm programs) for one execution mode."""
    doc = {"name": "bench", "views": ["4view"], "levels": [level],
           "methods": [{"name": "lm", "method": "lm", "lm": dataclasses.asdict(lm)}],
           "poses": {"named": [], "random": frames, "seed": 1, "spread": 0.5},
           "store_trace_dof": False,
           "run": {"batch": batch, "carve": carve, "fit": fit, "progress": False}}
    warm_doc = dict(doc, poses={"named": [], "random": max(batch, 1), "seed": 2, "spread": 0.5})
    sw.run_sweep(sw.sweep_config_from_dict(warm_doc), Path(tmp) / f"w{batch}{carve}{fit}", quiet=True)
    cfg = sw.sweep_config_from_dict(doc)
    t0 = time.perf_counter()
    table = sw.run_sweep(cfg, Path(tmp) / f"r{batch}{carve}{fit}", quiet=True)
    dt = time.perf_counter() - t0
    ok = sum(table.column("ok").to_pylist())
    return frames / dt, ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=7)
    ap.add_argument("--frames", type=int, default=64, help="frames per measurement (>= the largest batch)")
    ap.add_argument("--batches", default="1,8,64")
    ap.add_argument("--objective", choices=("full", "paper"), default="full", help="lm objective")
    ap.add_argument("--max-steps", type=int, default=None, help="lm iteration cap (default: LMSettings')")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds of the stage timings (medians)")
    ap.add_argument("--no-sweep", action="store_true", help="stage timings only")
    ap.add_argument("--json", help="write the numbers here")
    a = ap.parse_args(argv)
    batches = [int(x) for x in a.batches.split(",")]
    frames = max(a.frames, max(batches))
    lm = LMSettings(objective=a.objective)
    if a.max_steps:
        lm = dataclasses.replace(lm, max_steps=a.max_steps)
    model, cams = default_hand(), rig("4view")
    dev = jax.devices()[0]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"backend {jax.default_backend()} ({dev.device_kind}, {len(jax.local_devices())} device(s), "
          f"{os.cpu_count()} CPU cores, load {load:.1f}); level {a.level}, 4 views, lm objective {a.objective}, "
          f"{lm.max_steps} steps; {frames} frames")
    print(f"stages (warm programs; medians of {a.rounds} interleaved rounds):")
    res = {"backend": jax.default_backend(), "device": dev.device_kind, "cores": os.cpu_count(), "load": load,
           "level": a.level, "objective": a.objective, "max_steps": lm.max_steps, "frames": frames,
           "stages": stages(model, cams, a.level, lm, frames, batches, a.rounds)}
    print("compile (s): " + ", ".join(f"{k} {v:.1f}" for k, v in res["stages"]["compile_s"].items()))
    if not a.no_sweep:
        auto = sw.choose_execution(sw.RunOptions())
        print(f"run_sweep, end to end (rows/s, warm; auto here = batch {auto[0]}, carve {auto[1]}, fit {auto[2]}):")
        res["sweep"] = {}
        with tempfile.TemporaryDirectory() as tmp:
            for B in batches:
                modes = [("loop", "loop")] if B == 1 else [("loop", "loop"), ("batch", "vmap")]
                for carve, fit in modes:
                    rate, ok = sweep_rate(a.level, lm, frames, B, carve, fit, tmp)
                    res["sweep"][f"batch{B}_{carve}_{fit}"] = rate
                    print(f"  batch {B:3d}, carve {carve:5s}, fit {fit:4s}: {rate:7.2f} fitted frames/s "
                          f"({ok}/{frames} ok)", flush=True)
    st = res["stages"]
    best = max([("loop", st["loop"]["fps"])] + [(f"batch {b}", st[str(b)]["fps"]) for b in batches if b > 1],
               key=lambda x: x[1])
    print(f"fastest: {best[0]} at {best[1]:.2f} fitted frames/s "
          f"(target: >= 20 on this CPU, >= 2000 on a GPU); the loop on {workers()} threads against one: "
          f"{st['loop']['fps'] / st['loop1']['fps']:.2f}x")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
