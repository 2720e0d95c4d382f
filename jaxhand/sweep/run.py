"""Running a sweep: the execution policy (:func:`choose_execution`), :func:`run_sweep`,
which walks this process's work units through the stages and logs every finished chunk's
rows (skipping the rows already logged: a rerun resumes), and :func:`merge_results`,
which turns the logs into ``results.parquet`` and the summary.

Frames are simulated and degraded once per (pose, views, degradation), carved once per
level and start (the field's crop centred on the start pose's hand, as ``fit_frame``) and
fitted by every method. Several processes split the work units round-robin; each writes
its own row log; the last one to finish merges. The stages themselves are
:mod:`jaxhand.sweep.stages`, the files :mod:`jaxhand.sweep.store`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import numpy as np
import pyarrow as pa
from tqdm import tqdm

from ..errors import ConfigError, JaxhandError
from ..files import write_bytes_atomic
from ..fit import make_coverage, needs_coverage
from .config import RunOptions, SweepConfig
from .grid import RowKey, WorkUnit, enumerate_rows, row_id, work_units
from .rows import make_row
from .stages import PROCESS_TIMER, SweepContext, carve_frames, fit_frames, hand_centres, loop_group
from .store import RowLog, all_done, folder_config, mark_done, prepare_folder, read_rows, write_table_atomic
from .summary import format_summary, summary_csv, summary_table

__all__ = ["Execution", "choose_execution", "run_sweep", "merge_results"]


class Execution(NamedTuple):
    """How the stages run: frames per chunk, the carve mode (``loop``/``batch``), the fit
    mode (``loop``/``vmap``) and the devices the vmapped fit is sharded over."""

    batch: int
    carve: str
    fit: str
    n_devices: int


def choose_execution(run: RunOptions, backend: str | None = None) -> Execution:
    """Resolve ``auto`` in :class:`RunOptions`.

    On the CPU (measured by ``benchmarks/sweep.py`` on 2 cores, docs/sweeps.md) a per-frame
    loop beat both ``carve_batch`` and the vmapped fit, so ``auto`` loops, in chunks of
    :func:`jaxhand.sweep.stages.loop_group` frames whose fits run side by side on the CPU's
    threads; on an accelerator it batches 64 frames and shards the fit over every local
    device."""
    accel = (backend or jax.default_backend()) != "cpu"
    n_local = len(jax.local_devices())
    fit = run.fit if run.fit != "auto" else ("vmap" if accel else "loop")
    carve = run.carve if run.carve != "auto" else ("batch" if accel else "loop")
    batch = run.batch or (64 if accel or fit == "vmap" else loop_group())
    n_dev = 1 if fit == "loop" else min(run.devices or n_local, n_local)
    return Execution(batch, carve, fit, n_dev)


class _Case(NamedTuple):
    """A frame's carve at one (level, start): its index in the chunk's fields (None where
    a stage failed), occupied voxels, carve and field ms, and the error text."""

    index: int | None
    n_voxels: int
    t_carve_ms: float
    t_field_ms: float
    error: str


@dataclasses.dataclass
class _Frames:
    """A work unit's simulated frames, per pose: masks (or the simulation's error), their
    ms, the compile ms not yet reported on a row, and the coverage data made so far."""

    cams: list
    masks: dict = dataclasses.field(default_factory=dict)
    t_sim: dict = dataclasses.field(default_factory=dict)
    errors: dict = dataclasses.field(default_factory=dict)
    t_compile: dict = dataclasses.field(default_factory=dict)
    coverages: dict = dataclasses.field(default_factory=dict)
    t_coverage: dict = dataclasses.field(default_factory=dict)


class _Runner:
    """One process's share of a sweep: its work units and the rows it logs."""

    def __init__(self, cfg: SweepConfig, out: Path, model, pid: int, on_rows):
        self.cfg, self.pid, self.on_rows = cfg, pid, on_rows
        self.ex = choose_execution(cfg.run)
        self.backend = jax.default_backend()
        self.ctx = SweepContext(cfg, model)
        self.timer = PROCESS_TIMER
        self.timer.total_ms = 0.0
        self.done = set(read_rows(out).column("row_id").to_pylist())
        self.log: RowLog | None = None
        self.logged = 0
        self.bar = None

    def ids(self, unit: WorkUnit) -> list[str]:
        return [row_id(self.cfg, k, self.ctx.names) for k in unit.keys(self.cfg)]

    def run_unit(self, u: WorkUnit):
        """Simulate, carve and fit the frames of ``u`` that rows not yet logged need, and
        log those rows (a record batch per level, start and method)."""
        cfg = self.cfg
        L, M, S = len(cfg.levels), len(cfg.methods), len(cfg.starts)
        todo = {(lv, m, s): [p for p in u.poses if row_id(cfg, RowKey(p, u.view, u.deg, s, lv, m), self.ctx.names)
                            not in self.done]
                for lv in range(L) for m in range(M) for s in range(S)}
        need = sorted({p for ps in todo.values() for p in ps})
        if not need:
            return
        frames = self._simulate(u, need)
        for lv in range(L):
            for s in range(S):
                poses = sorted({p for m in range(M) for p in todo[(lv, m, s)]})
                if poses:
                    cases, starts, fields = self._carve(u, frames, lv, s, poses)
                    for m in range(M):
                        if todo[(lv, m, s)]:
                            self._fit(u, frames, lv, s, m, todo[(lv, m, s)], cases, starts, fields)

    def _simulate(self, u: WorkUnit, poses) -> _Frames:
        fr = _Frames(self.ctx.cameras(u.view, u.deg))
        for p in poses:
            fr.t_compile[p] = 0.0
            try:
                fr.masks[p], fr.t_sim[p], fr.t_compile[p] = self.timer.timed(
                    ("sim", self.cfg.views[u.view]), lambda: self.ctx.simulate(p, u.view, u.deg))
            except JaxhandError as e:
                fr.errors[p] = f"simulate: {type(e).__name__}: {e}"
                fr.t_sim[p] = 0.0
        return fr

    def _carve(self, u: WorkUnit, fr: _Frames, lv: int, s: int, poses):
        cfg = self.cfg
        ok = [p for p in poses if p in fr.masks]
        starts = {p: self.ctx.start_pose(p, s) for p in poses}
        # As fit_frame: each field's crop is centred on its start pose's hand (so a frame is
        # carved once per level and start).
        cv = carve_frames([fr.masks[p] for p in ok], fr.cams, cfg.levels[lv], center=cfg.center, size=cfg.size,
                          timer=self.timer, views=cfg.views[u.view], mode=self.ex.carve, batch=self.ex.batch,
                          crop_centers=hand_centres(self.ctx.model, [starts[p] for p in ok]))
        cases = {p: _Case(i if cv.fields.ok(i) else None, cv.n_voxels[i], cv.t_carve_ms[i], cv.t_field_ms[i],
                          cv.errors[i]) for i, p in enumerate(ok)}
        for i, p in enumerate(ok):
            fr.t_compile[p] += cv.t_compile_ms[i]
        for p in poses:
            cases.setdefault(p, _Case(None, 0, 0.0, 0.0, fr.errors.get(p, "")))
        return cases, starts, cv.fields

    def _coverages(self, fr: _Frames, poses):
        for p in poses:
            if p not in fr.coverages:
                t0 = time.perf_counter()
                fr.coverages[p] = make_coverage(fr.masks[p], fr.cams, self.cfg.center)
                fr.t_coverage[p] = (time.perf_counter() - t0) * 1e3

    def _fit(self, u: WorkUnit, fr: _Frames, lv: int, s: int, m: int, poses, cases, starts, fields):
        cfg, ms = self.cfg, self.cfg.methods[m]
        good = [p for p in poses if cases[p].index is not None]
        need_cov = needs_coverage(ms.method, ms.settings)
        if need_cov:
            self._coverages(fr, good)
        fits = fit_frames(ms, self.ctx.model, fields, [cases[p].index for p in good], [starts[p] for p in good],
                          [fr.coverages.get(p) for p in good], mode=self.ex.fit, batch=self.ex.batch,
                          n_devices=self.ex.n_devices, timer=self.timer,
                          key=(ms.method, ms.settings, cfg.levels[lv], len(fr.cams)))
        fit_of = dict(zip(good, fits))
        if need_cov:  # the coverage data is part of the fit's cost (as in fit_frame)
            fit_of = {p: f._replace(t_fit_ms=f.t_fit_ms + fr.t_coverage[p]) for p, f in fit_of.items()}
        rows = []
        for p in poses:
            c = cases[p]
            rows.append(make_row(cfg, self.ctx, RowKey(p, u.view, u.deg, s, lv, m), starts[p], fit_of.get(p),
                                 n_voxels=c.n_voxels, t_sim_ms=fr.t_sim[p], t_carve_ms=c.t_carve_ms,
                                 t_field_ms=c.t_field_ms, t_compile_ms=fr.t_compile[p], error=c.error,
                                 backend=self.backend, process=self.pid))
            fr.t_compile[p] = 0.0  # compile time counts once, on the first row that paid it
        self._append(rows)

    def _append(self, rows):
        self.log.append(rows)
        self.logged += len(rows)
        self.done.update(r["row_id"] for r in rows)
        if self.bar is not None:
            self.bar.update(len(rows))
        if self.on_rows is not None:
            self.on_rows(self.logged)


def _progress(r: _Runner, units, nproc: int):
    total = sum(len(u.poses) for u in units) * len(r.cfg.levels) * len(r.cfg.methods) * len(r.cfg.starts)
    done = sum(1 for u in units for i in r.ids(u) if i in r.done)
    label = f"sweep {r.cfg.name}" + (f" [{r.pid}/{nproc}]" if nproc > 1 else "")
    return tqdm(total=total, initial=done, unit="fit", desc=label, dynamic_ncols=True, smoothing=0.1, file=sys.stderr)


def run_sweep(cfg: SweepConfig, out, *, restart: bool = False, model=None, process_id: int | None = None,
              num_processes: int | None = None, on_rows: Callable[[int], None] | None = None,
              quiet: bool = False, merge: bool = True):
    """Run (or resume) the sweep ``cfg`` into the folder ``out``.

    Rows already logged there are skipped; a folder made by a different config raises
    :class:`SweepRefused` (``restart=True`` discards it instead). With several processes
    (``process_id``/``num_processes``, default ``jax.process_index()``/``process_count()``)
    each runs its round-robin share of the work units. ``on_rows(n)`` is called after each
    logged batch with the number of rows this call has logged (tests interrupt through it).

    Returns the merged ``pyarrow.Table`` when this call completed the grid (and ``merge``),
    else ``None``.
    """
    out = Path(out)
    pid = jax.process_index() if process_id is None else process_id
    nproc = jax.process_count() if num_processes is None else num_processes
    if restart and nproc > 1:
        raise ConfigError("restart with several processes would let one delete another's fresh rows: "
                          "clear the folder once (a one-process --restart, or rm) and start the processes again")
    prepare_folder(cfg, out, restart)
    r = _Runner(cfg, out, model, pid, on_rows)
    units = [u for i, u in enumerate(work_units(cfg, r.ex.batch)) if i % nproc == pid]
    if cfg.run.progress and not quiet:
        r.bar = _progress(r, units, nproc)
    r.log = RowLog(out, pid)
    t_start = time.perf_counter()
    try:
        for u in units:
            r.run_unit(u)
    except KeyboardInterrupt:
        if not quiet:
            print(f"\ninterrupted: {r.logged} rows of this run are saved in {r.log.path}; "
                  "rerun the same command to resume", file=sys.stderr)
        raise
    finally:
        r.log.close()
        if r.bar is not None:
            r.bar.close()
    if not quiet and r.logged:
        dt = time.perf_counter() - t_start
        print(f"process {pid}: {r.logged} rows in {dt:.1f} s ({r.logged / max(dt, 1e-9):.2f} fits/s, of which "
              f"{r.timer.total_ms / 1e3:.1f} s compiling; batch {r.ex.batch}, carve {r.ex.carve}, fit {r.ex.fit}, "
              f"{r.ex.n_devices} device(s), {r.backend})", file=sys.stderr)
    mark_done(out, pid, nproc, r.logged)
    if not merge or not all_done(out, nproc):
        return None  # with several processes, the last to finish merges
    try:
        return merge_results(out, cfg=cfg, quiet=quiet)
    except ConfigError as e:
        if not quiet:
            print(f"not merged yet: {e}", file=sys.stderr)
        return None


def merge_results(out, *, cfg: SweepConfig | None = None, quiet: bool = False, allow_missing: bool = False):
    """Merge the row logs of every process under ``out`` into ``out/results.parquet``
    (grid order, no duplicates; written atomically) and write ``summary.md``/``.csv``.
    Raises :class:`ConfigError` if rows are missing (unless ``allow_missing``)."""
    out = Path(out)
    cfg = cfg or folder_config(out)
    tab = read_rows(out)
    expected = {row_id(cfg, k) for k in enumerate_rows(cfg)}
    have = set(tab.column("row_id").to_pylist())
    extra = have - expected
    if extra:
        raise ConfigError(f"{out}: {len(extra)} logged rows are not in the sweep's grid (e.g. {sorted(extra)[0]})")
    missing = expected - have
    if missing and not allow_missing:
        raise ConfigError(f"{out}: {len(missing)} of {len(expected)} rows are missing (e.g. {sorted(missing)[0]}); "
                          "run the sweep again to finish it, or merge with allow_missing")
    order = np.argsort(np.asarray(tab.column("row_index").to_pylist(), np.int64), kind="stable")
    tab = tab.take(pa.array(order))
    meta = dict(tab.schema.metadata or {})
    meta[b"jaxhand.sweep_config"] = (out / "sweep.json").read_bytes()
    tab = tab.replace_schema_metadata(meta)
    write_table_atomic(out / "results.parquet", tab)
    rows = summary_table(tab)
    write_bytes_atomic(out / "summary.md", (format_summary(rows) + "\n").encode())
    write_bytes_atomic(out / "summary.csv", summary_csv(rows).encode())
    if not quiet:
        print(f"wrote {out / 'results.parquet'} ({tab.num_rows} rows)")
        print(format_summary(rows))
    return tab
