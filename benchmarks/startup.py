"""Startup benchmark: the README's first command, ``python -m jaxhand.fit --method lm``, run
as a subprocess on a fresh compilation cache folder (the first run: everything compiles)
and again on the same folder (the second run: compiled programs come from the cache).

    python benchmarks/startup.py                 # cache off, first, second, a profiled second run
    python benchmarks/startup.py --repeat 3      # each run 3 times (the timings are noisy)
    python benchmarks/startup.py --no-baseline --no-profile --min-compile-time 1   # JAX's threshold

Prints, beside the speed issue's targets, its before figures and this session's own before
figure (the command with the cache off, ``JAXHAND_CACHE=off``): the wall time of each run,
its CPU time (user + system: less sensitive to other load than the wall time), the time the
command itself reports as compilation ("first frame with compilation"), and the peak
resident memory of the child (``os.wait4``'s ``ru_maxrss``). The profiled run
repeats the second run with JAX's monitoring events recorded in the child (trace,
lowering to MLIR, backend compile or cache load, per jitted function) and JAX's cache
hit / miss log lines, and prints where the second run's time goes.

Each run gets its own working folder (the command writes ``out/fit/default.json`` there)
and ``JAXHAND_CACHE_DIR`` pointing at the benchmark's cache folder; JAX's own
``JAX_COMPILATION_CACHE_DIR`` is removed from the child's environment.
"""

from __future__ import annotations

import argparse
import collections
import importlib
import json
import logging
import os
import re
import runpy
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jax import monitoring

COMMAND = ["-m", "jaxhand.fit", "--method", "lm"]
TARGETS = {"first run wall s": 15.0, "second run wall s": 4.0, "first run peak GB": 1.0,
           "second run peak GB": 1.0}
BEFORE = {"first run wall s": "39-41", "second run wall s": "39", "first run peak GB": "1.87",
          "second run peak GB": "1.87", "first run CPU s": "-", "second run CPU s": "-",
          "first run compile s": "29", "second run compile s": "29 (9.6 with JAX's cache by env)"}
EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile"}
_HIT = re.compile(r"Persistent compilation cache hit for '([^']+)'")
_MISS = re.compile(r"PERSISTENT COMPILATION CACHE MISS for '([^']+)'")
_WRITE = re.compile(r"Writing (\S+) to persistent compilation cache")
_COMPILE_LINE = re.compile(r"first frame with compilation: ([0-9.]+) s")


# ---------------------------------------------------------------- the profiled child


def _child(out_json: str, argv: list[str]) -> None:
    """Run ``python -m jaxhand.fit argv`` in this process with JAX's compile events and
    cache log lines recorded; write them to ``out_json``."""
    t_start = time.time()
    spans, cache = [], collections.defaultdict(collections.Counter)

    def on_span(event, start, end, **kw):
        if event in EVENTS:
            spans.append((EVENTS[event], kw.get("fun_name", "?"), start, end))

    class Lines(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            for kind, rx in (("hit", _HIT), ("miss", _MISS), ("write", _WRITE)):
                m = rx.search(msg)
                if m:
                    cache[m.group(1)][kind] += 1

    monitoring.register_event_time_span_listener(on_span)
    for name in ("jax._src.compiler", "jax._src.compilation_cache"):
        lg = logging.getLogger(name)
        lg.setLevel(logging.DEBUG)
        lg.propagate = False
        lg.addHandler(Lines())
    sys.argv = ["python -m jaxhand.fit", *argv]
    t_import = time.time()
    importlib.import_module("jaxhand")  # here, not at the top: after the listeners, timed apart
    t_imported = time.time()
    code = 0
    try:
        runpy.run_module("jaxhand.fit", run_name="__main__", alter_sys=True)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 0
    doc = {"start": t_start, "import": [t_import, t_imported], "end": time.time(), "code": code,
           "spans": spans, "cache": {k: dict(v) for k, v in cache.items()}}
    Path(out_json).write_text(json.dumps(doc))


# ---------------------------------------------------------------- running the command


def _env(cache: Path, min_compile_s: float | None) -> dict:
    env = dict(os.environ)
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAXHAND_CACHE", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(k, None)
    env["JAXHAND_CACHE_DIR"] = str(cache)
    if min_compile_s is not None:  # jaxhand.compile_cache leaves a threshold set by the user
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(min_compile_s)
    return env


def _run(argv: list[str], env: dict) -> dict:
    """One child process: wall time, peak RSS (GB), the command's own compile figure."""
    with tempfile.TemporaryDirectory(prefix="jaxhand-startup-run-") as cwd:
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, *argv], cwd=cwd, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
        out = p.stdout.read()
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
    m = _COMPILE_LINE.search(out)
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "peak_gb": usage.ru_maxrss * 1024 / 1e9, "code": p.returncode,
            "compile_s": float(m.group(1)) if m else float("nan"), "output": out}


def _cache_stats(cache: Path) -> tuple[int, float]:
    files = [f for f in cache.rglob("*") if f.is_file()]
    return len(files), sum(f.stat().st_size for f in files) / 1e6


# ---------------------------------------------------------------- the profile


def _union(intervals) -> float:
    total, end = 0.0, -float("inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _name(fun: str) -> str:
    """One name per function: trace events say ``f``, lowering ``jit(f)``, the cache ``jit_f``."""
    if fun.startswith("jit(") and fun.endswith(")"):
        return fun[4:-1]
    return fun[4:] if fun.startswith("jit_") else fun


def _profile_rows(doc: dict):
    """Per jitted function: traces, trace / lower / compile-or-load seconds, cache lines."""
    rows = collections.defaultdict(lambda: collections.Counter())
    for kind, fun, a, b in doc["spans"]:
        rows[_name(fun)][kind] += b - a
        rows[_name(fun)][f"n_{kind}"] += 1
    for module, counts in doc["cache"].items():
        rows[_name(module)].update({f"cache_{k}": v for k, v in counts.items()})
    return sorted(rows.items(), key=lambda kv: -(kv[1]["trace"] + kv[1]["lower"] + kv[1]["compile"]))


def _print_profile(doc: dict, wall: float, top: int) -> None:
    imp = doc["import"][1] - doc["import"][0]
    by_kind = {k: _union([(a, b) for kk, _, a, b in doc["spans"] if kk == k]) for k in EVENTS.values()}
    any_jax = _union([(a, b) for _, _, a, b in doc["spans"]])
    run = doc["end"] - doc["import"][1]
    print(f"\nwhere a second run's {wall:.1f} s go (profiled run; overlapping spans counted once):")
    print(f"  interpreter start, import jax, exit              {wall - (doc['end'] - doc['start']):6.2f} s")
    print(f"  import jaxhand                                    {imp:6.2f} s  (its compiles included below)")
    for k, label in (("trace", "tracing to jaxprs"), ("lower", "lowering to MLIR"),
                     ("compile", "backend compile or cache load")):
        print(f"  {label:<49} {by_kind[k]:6.2f} s")
    print(f"  the command's run after import, less all of that  {run - any_jax + _overlap_import(doc):6.2f} s"
          "  (the work itself, Python, I/O)")
    rows = _profile_rows(doc)
    hits = sum(r["cache_hit"] for _, r in rows)
    misses = sum(r["cache_miss"] for _, r in rows)
    print(f"  persistent cache: {hits} hits, {misses} misses, {sum(r['cache_write'] for _, r in rows)} written")
    print(f"\nper jitted function, by trace + lower + compile (top {top} of {len(rows)}):")
    print(f"  {'function':<34}{'traces':>7}{'trace s':>9}{'lower s':>9}{'compile s':>10}{'hit':>5}{'miss':>5}")
    for fun, r in rows[:top]:
        print(f"  {fun[:33]:<34}{r['n_trace']:>7}{r['trace']:>9.3f}{r['lower']:>9.3f}{r['compile']:>10.3f}"
              f"{r['cache_hit']:>5}{r['cache_miss']:>5}")
    rest = rows[top:]
    if rest:
        s = [sum(r[k] for _, r in rest) for k in ("trace", "lower", "compile")]
        print(f"  {'(the other ' + str(len(rest)) + ')':<34}{sum(r['n_trace'] for _, r in rest):>7}"
              f"{s[0]:>9.3f}{s[1]:>9.3f}{s[2]:>10.3f}")


def _overlap_import(doc: dict) -> float:
    """JAX time spent during the import (already inside the import's figure)."""
    a0, a1 = doc["import"]
    return _union([(max(a, a0), min(b, a1)) for _, _, a, b in doc["spans"] if b > a0 and a < a1])


# ---------------------------------------------------------------- main


def _summary(runs: dict[str, list[dict]]) -> None:
    """The table: each figure beside the issue's target and before figure, and beside this
    session's own before (``--baseline``: the command with the cache off, as it was)."""
    def fig(kind, key):
        v = [r[key] for r in runs.get(kind, [])]
        if not v:
            return "-"
        return f"{min(v):.2f}" + (f" (max {max(v):.2f}, n={len(v)})" if len(v) > 1 else "")

    rows = [("first run wall s", "first", "wall_s"), ("second run wall s", "second", "wall_s"),
            ("first run CPU s", "first", "cpu_s"), ("second run CPU s", "second", "cpu_s"),
            ("first run peak GB", "first", "peak_gb"), ("second run peak GB", "second", "peak_gb"),
            ("first run compile s", "first", "compile_s"), ("second run compile s", "second", "compile_s")]
    print(f"\n{'what':<22}{'target':>9}{'before (issue)':>34}{'before (now)':>14}   measured (min of runs)")
    for name, kind, key in rows:
        t = TARGETS.get(name)
        print(f"{name:<22}{'<= ' + str(t) if t else '':>9}{BEFORE[name]:>34}{fig('baseline', key):>14}"
              f"   {fig(kind, key)}")


def _print_run(label: str, r: dict) -> None:
    print(f"{label}: wall {r['wall_s']:6.2f} s (CPU {r['cpu_s']:6.2f} s), reported compile {r['compile_s']:5.1f} s, "
          f"peak {r['peak_gb']:.2f} GB, exit {r['code']}")
    if r["code"]:
        print(r["output"][-3000:])


def _runs(args, tmp: Path) -> dict[str, list[dict]]:
    """The timed runs: per repeat, [a cache-off baseline,] a first run on an emptied cache
    folder and a second run on what it left."""
    cache, runs = tmp / "cache", collections.defaultdict(list)
    for i in range(args.repeat):
        if args.baseline:
            env = _env(tmp / "unused", args.min_compile_time) | {"JAXHAND_CACHE": "off"}
            runs["baseline"].append(_run(COMMAND, env))
            _print_run(f"run {i + 1} cache off", runs["baseline"][-1])
        shutil.rmtree(cache, ignore_errors=True)
        runs["first"].append(_run(COMMAND, _env(cache, args.min_compile_time)))
        _print_run(f"run {i + 1} first    ", runs["first"][-1])
        n, mb = _cache_stats(cache)
        print(f"           the cache folder after it: {n} files, {mb:.1f} MB")
        runs["second"].append(_run(COMMAND, _env(cache, args.min_compile_time)))
        _print_run(f"run {i + 1} second   ", runs["second"][-1])
        added = _cache_stats(cache)[0] - n  # > 0: misses (programs the first run left out, or new code)
        print(f"           entries it added: {added}")
    return runs


def _profile(args, tmp: Path) -> tuple[dict | None, dict]:
    """A second run (on the cache the timed runs left) with the child's JAX events recorded."""
    prof = tmp / "profile.json"
    child = [str(Path(__file__).resolve()), "--child", str(prof), "--", *COMMAND[2:]]
    r = _run(child, _env(tmp / "cache", args.min_compile_time))
    return (json.loads(prof.read_text()) if prof.exists() else None), r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs of each kind (a fresh cache each first run)")
    ap.add_argument("--no-baseline", dest="baseline", action="store_false",
                    help="skip the run with the cache off (this session's before figure)")
    ap.add_argument("--no-profile", action="store_true", help="skip the profiled second run")
    ap.add_argument("--top", type=int, default=25, help="functions listed in the profile")
    ap.add_argument("--min-compile-time", type=float, default=None, metavar="S",
                    help="the cache's compile-time threshold in the children (default: jaxhand's)")
    ap.add_argument("--json", default=None, help="also write the figures (and the profile) here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("rest", nargs="*", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child, args.rest)
        return 0
    print("timings on a shared machine are noisy: compare runs of one session only")
    doc = None
    with tempfile.TemporaryDirectory(prefix="jaxhand-startup-") as tmp:
        runs = _runs(args, Path(tmp))
        if not args.no_profile:
            doc, r = _profile(args, Path(tmp))
    _summary(runs)
    if doc is not None:
        _print_profile(doc, r["wall_s"], args.top)
    elif not args.no_profile:
        print("the profiled run wrote no profile:\n" + r["output"][-3000:])
    if args.json:
        Path(args.json).write_text(json.dumps({**runs, "profile": doc}, indent=1))
    return 0 if all(not r["code"] for v in runs.values() for r in v) else 1


if __name__ == "__main__":
    sys.exit(main())
