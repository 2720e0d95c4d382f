"""The sweep command line, ``python -m jaxhand.sweep`` (installed: ``jaxhand-sweep``):
run or resume a sweep, merge a sweep folder's parts, or draw a results file's figures.

    python -m jaxhand.sweep --config configs/sweep_small.toml --out runs/small
    python -m jaxhand.sweep --config configs/sweep_small.toml --out runs/small --set levels=[5,6]
    python -m jaxhand.sweep --plot runs/small/results.parquet --out runs/small/figures
    python -m jaxhand.sweep --merge runs/small

The flags become ``--set`` overrides of the config (:func:`flag_overrides`); the work is
:func:`jaxhand.sweep.run_sweep` / :func:`jaxhand.sweep.merge_results` /
:func:`jaxhand.viz.plot_results`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

from ..errors import ConfigError, JaxhandError
from ..viz import plot_results
from .config import load_sweep_config
from .run import merge_results, run_sweep

__all__ = ["parse_args", "flag_overrides", "main"]


def parse_args(argv=None) -> argparse.Namespace:
    """The parsed command line (``argv``: the arguments, ``None``: ``sys.argv[1:]``)."""
    ap = argparse.ArgumentParser(prog="python -m jaxhand.sweep", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="See docs/sweeps.md for the config format and the result columns.")
    ap.add_argument("--config", help="sweep TOML (configs/sweep_*.toml); omitted: the defaults")
    ap.add_argument("--out", help="sweep folder (with --plot: the figure folder)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key with a TOML value, e.g. --set levels=[5,6] --set poses.random=8")
    ap.add_argument("--levels", help="comma-separated octree levels, e.g. 5,6,7,8")
    ap.add_argument("--views", help="comma-separated view sets, e.g. 3view,4view,ring6")
    ap.add_argument("--methods", help="comma-separated methods: paper, lm, lm-paper, lm-full")
    ap.add_argument("--poses", help="comma-separated named poses")
    ap.add_argument("--random", type=int, help="number of random poses")
    ap.add_argument("--seed", type=int, help="seed of the random poses")
    ap.add_argument("--batch", type=int, help="frames per chunk (0 = auto)")
    ap.add_argument("--carve-mode", choices=("auto", "loop", "batch"))
    ap.add_argument("--fit-mode", choices=("auto", "loop", "vmap"))
    ap.add_argument("--devices", type=int, help="local devices to shard the vmapped fit over (0 = all)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--compile-cache", metavar="DIR",
                    help="JAX persistent compilation cache folder (reruns skip most compile time)")
    ap.add_argument("--restart", action="store_true", help="discard results of another config in --out")
    ap.add_argument("--coordinator", help="host:port of process 0 (multi-process run, jax.distributed)")
    ap.add_argument("--num-processes", type=int)
    ap.add_argument("--process-id", type=int)
    ap.add_argument("--distributed", action="store_true",
                    help="call jax.distributed.initialize() with auto-detected cluster settings (SLURM, ...)")
    ap.add_argument("--merge", metavar="DIR", help="merge the row logs of a sweep folder into results.parquet")
    ap.add_argument("--allow-missing", action="store_true", help="with --merge: merge an unfinished sweep")
    ap.add_argument("--plot", metavar="RESULTS", help="draw the standard figures of a results.parquet into --out")
    return ap.parse_args(argv)


def flag_overrides(a: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides of parsed arguments: ``--set`` itself, then one per shortcut
    flag (``--levels 5,6`` -> ``levels=[5,6]``, ``--batch 8`` -> ``run.batch=8``, ...)."""
    s = list(a.set)
    csv = lambda x: "[" + ",".join(json.dumps(t.strip()) for t in x.split(",") if t.strip()) + "]"  # noqa: E731
    if a.levels:
        s.append(f"levels=[{a.levels}]")
    if a.views:
        s.append(f"views={csv(a.views)}")
    if a.methods:
        s.append(f"methods={csv(a.methods)}")
    if a.poses is not None:
        s.append(f"poses.named={csv(a.poses)}")
    for key, val in (("poses.random", a.random), ("poses.seed", a.seed), ("run.batch", a.batch),
                     ("run.devices", a.devices)):
        if val is not None:
            s.append(f"{key}={val}")
    if a.carve_mode:
        s.append(f'run.carve="{a.carve_mode}"')
    if a.fit_mode:
        s.append(f'run.fit="{a.fit_mode}"')
    if a.no_progress:
        s.append("run.progress=false")
    return s


def _start_jax(a: argparse.Namespace):
    """The compilation cache and ``jax.distributed``, before anything touches a JAX backend
    (the config's validation does)."""
    if a.compile_cache:
        jax.config.update("jax_compilation_cache_dir", str(a.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    if a.distributed:
        jax.distributed.initialize()
    elif a.coordinator:
        if a.num_processes is None or a.process_id is None:
            raise ConfigError("--coordinator needs --num-processes and --process-id")
        jax.distributed.initialize(coordinator_address=a.coordinator, num_processes=a.num_processes,
                                   process_id=a.process_id)


def main(argv=None) -> int:
    """The command; returns the exit status (2 for a jaxhand error, 130 when interrupted)."""
    a = parse_args(argv)
    try:
        if a.plot:
            for p in plot_results(a.plot, Path(a.out or Path(a.plot).parent / "figures")):
                print(p)
            return 0
        if a.merge:
            merge_results(a.merge, allow_missing=a.allow_missing)
            return 0
        if not a.out:
            raise ConfigError("--out is required (the sweep folder)")
        _start_jax(a)
        run_sweep(load_sweep_config(a.config, flag_overrides(a)), a.out, restart=a.restart)
        return 0
    except JaxhandError as e:
        print(f"error: {e.for_cli()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
