"""Sweeps: simulate -> carve -> fit over a grid of poses x views x degradations x starts x
octree levels x methods, one results row per (case, method).

    python -m jaxhand.sweep --config configs/sweep_small.toml --out runs/small
    python -m jaxhand.sweep --plot runs/small/results.parquet --out runs/small/figures
    python -m jaxhand.sweep --merge runs/small

**The grid** (:class:`SweepConfig`, read from TOML by :func:`load_sweep_config`): poses
(named and/or ``random`` natural poses with a seed and spread), view sets (rig names),
silhouette degradations, start poses, octree levels, methods (``paper``, ``lm`` and its
objective variants). A *case* is one (pose, views, degradation, start, level); each case
is fitted by every method.

**Execution.** Frames are simulated and degraded once per (pose, views, degradation),
carved once per level and start (the field's crop centred on the start pose's hand, as
``fit_frame``) and fitted by every method. Frames of the same shapes go in chunks of
``run.batch``; per stage the chunk is either looped (one jitted call per frame) or batched
(``carve_batch``; :func:`jaxhand.fit.fit_batch`, a ``vmap`` of the fit, sharded over the
local devices with ``jax.sharding``). ``auto`` picks by backend, from
``benchmarks/sweep.py``: on a CPU a loop (the vmapped solve and ``carve_batch`` were slower
there, see docs/sweeps.md), on an accelerator the batch. Several processes
(``--num-processes``, ``jax.distributed.initialize``) split the work units (chunks)
round-robin; each writes its own row log; the last one to finish (or ``--merge``) merges
them.

**Results** live in the ``--out`` folder: ``sweep.json`` (the config and its hash),
``rows/*.arrows`` (append-only Arrow IPC logs, one per process run, a record batch per
fitted chunk, fsynced), and, when the grid is complete, ``results.parquet`` (sorted in grid
order, written atomically) and ``summary.md``/``summary.csv``. Rerunning the same command
resumes: finished rows are read back from the logs and not recomputed; a truncated last
batch of a killed run is ignored (and recomputed). A changed config is refused
(``--restart`` discards the old rows). Columns: :data:`COLUMNS`.

The modules, one concern each: :mod:`~jaxhand.sweep.config` (specs, TOML, identity and
hash), :mod:`~jaxhand.sweep.grid` (row keys, order, work units), :mod:`~jaxhand.sweep.rows`
(columns, schema, a row's values), :mod:`~jaxhand.sweep.stages` (simulate, carve, field,
fit, timed), :mod:`~jaxhand.sweep.store` (the folder, row logs, Parquet),
:mod:`~jaxhand.sweep.run` (execution policy, run, merge), :mod:`~jaxhand.sweep.summary`,
:mod:`~jaxhand.sweep.cli`. This package only re-exports their public names.
"""

from ..errors import ConfigError
from .config import (START_KINDS, DegradationSpec, MethodSpec, PoseSpec, RunOptions, StartSpec, SweepConfig,
                     SweepRefused, apply_overrides, config_from_identity, config_hash, config_identity,
                     identity_changes, load_sweep_config, sweep_config_from_dict, view_cameras)
from .grid import RowKey, WorkUnit, enumerate_rows, pose_names, row_id, row_index, work_units
from .rows import COLUMNS, SCHEMA, make_row, pose_degrees_mm
from .stages import (PROCESS_TIMER, CarvedFrames, CompileTimer, FrameFields, FrameFit, SweepContext, carve_frames,
                     fit_frames, hand_centres)
from .store import (SUMMARY_FILES, RowLog, all_done, folder_config, mark_done, prepare_folder, read_rows,
                    write_table_atomic)
from .run import Execution, choose_execution, merge_results, run_sweep
from .summary import format_summary, summary_csv, summary_table
from .cli import flag_overrides, main, parse_args

__all__ = [
    # the public names of the former jaxhand/sweep.py
    "PoseSpec", "DegradationSpec", "StartSpec", "MethodSpec", "RunOptions", "SweepConfig",
    "load_sweep_config", "sweep_config_from_dict", "apply_overrides", "config_identity",
    "config_hash", "enumerate_rows", "run_sweep", "merge_results", "read_rows", "summary_table",
    "format_summary", "choose_execution", "COLUMNS", "SweepRefused", "main", "RowKey", "row_id",
    "hand_centres", "ConfigError",
    # config
    "START_KINDS", "view_cameras", "config_from_identity", "identity_changes",
    # grid and rows
    "WorkUnit", "pose_names", "row_index", "work_units", "SCHEMA", "make_row", "pose_degrees_mm",
    # stages (benchmarks/sweep.py times these)
    "SweepContext", "CompileTimer", "PROCESS_TIMER", "FrameFields", "CarvedFrames", "FrameFit",
    "carve_frames", "fit_frames",
    # store, run, summary, command line
    "RowLog", "SUMMARY_FILES", "prepare_folder", "folder_config", "mark_done", "all_done", "write_table_atomic",
    "Execution", "summary_csv", "parse_args", "flag_overrides",
]
