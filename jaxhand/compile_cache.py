"""JAX's persistent compilation cache, on by default for jaxhand.

What it holds: :func:`configure`, called once when ``jaxhand`` is imported, which points
JAX's persistent compilation cache at the per-user cache folder
(``$XDG_CACHE_HOME/jaxhand/jax-<jax version>``, else ``~/.cache/jaxhand/jax-<version>``) so
that a second process loads the compiled fitters from disk instead of compiling them again;
:func:`cache_dir` (where the cache is now, or ``None``) and :func:`default_dir`.

How a user moves it or turns it off, first match wins:

* JAX's own settings are respected: when ``JAX_COMPILATION_CACHE_DIR`` is set, or
  ``jax.config.jax_compilation_cache_dir`` was set (or ``jax_enable_compilation_cache``
  switched off) before ``jaxhand`` was imported, jaxhand changes nothing, thresholds
  included.
* ``JAXHAND_CACHE=off`` (or ``0``, ``false``, ``no``) turns jaxhand's default off.
* ``JAXHAND_CACHE_DIR=/path`` uses that folder as it is (no version subfolder).

The thresholds keep every program (``MIN_COMPILE_TIME_S = 0``, ``MIN_ENTRY_SIZE_BYTES =
0``), by measurement (``benchmarks/startup.py --min-compile-time S``, this 2-core CPU):
``python -m jaxhand.fit --method lm`` compiles ~230 programs, 7 over JAX's default of 1 s
(the fit, carving, the field: ~87 % of the compile time) and ~200 one-op eager programs of
10-60 ms each (~5 s together). Loading one of those from disk costs a few ms, so keeping
them all (221 files, 2.4 MB) made the second run ~12 s shorter than JAX's default
threshold and ~1-3 s shorter than a 0.05 s one, whose writes also vary from run to run
(a program compiled in 0.04 s once and 0.06 s the next is written by the second run). A
threshold the user set (``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``,
``JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES``) is kept. Only the XLA backend compile is
cached here: tracing and lowering to MLIR would still run in every process, which
:mod:`jaxhand.program_cache` saves for the fitters by keeping their exported programs in
the ``programs`` subfolder.

A limit that is not the cache's: XLA's CPU backend maps every compiled kernel's code
into memory separately (a program like ``skin`` takes ~500 of Linux's memory mappings), so
a process that keeps thousands of programs alive comes near ``vm.max_map_count`` (65,530
by default), past which XLA crashes (a segfault or an abort, seen in the whole test suite
run in one process: 38,600 mappings at 60 % of it). A CLI run compiles ~230 programs. The
suite therefore runs in two worker processes (pyproject.toml's pytest options).

It does not hold cache eviction (JAX's ``jax_compilation_cache_max_size`` stays unlimited:
its eviction needs the ``filelock`` package; the per-version folder lets old entries be
deleted whole) nor any timing or tracing code (``jaxhand.tracing``).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

__all__ = ["configure", "cache_dir", "default_dir", "switched_off", "MIN_COMPILE_TIME_S", "MIN_ENTRY_SIZE_BYTES"]

MIN_COMPILE_TIME_S = 0.0
MIN_ENTRY_SIZE_BYTES = 0
_OFF = {"0", "off", "false", "no", "none"}


def switched_off(variable: str) -> bool:
    """Whether the environment ``variable`` says off (``0``, ``off``, ``false``, ``no``,
    ``none``; unset: on): ``JAXHAND_CACHE`` here, ``JAXHAND_PROGRAMS`` for
    :mod:`jaxhand.program_cache`."""
    return os.environ.get(variable, "on").strip().lower() in _OFF


def default_dir() -> Path:
    """The per-user cache folder for this JAX version: ``$XDG_CACHE_HOME/jaxhand/jax-<v>``,
    ``~/.cache/jaxhand/jax-<v>`` when ``XDG_CACHE_HOME`` is unset or not absolute."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "jaxhand" / f"jax-{jax.__version__}"


def _user_configured_jax() -> bool:
    """Whether the user already set JAX's cache (environment or ``jax.config``)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return True
    return (jax.config.jax_compilation_cache_dir is not None
            or not jax.config.jax_enable_compilation_cache)


def configure(directory: str | os.PathLike | None = None, *, enabled: bool | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``directory`` (default: from
    ``JAXHAND_CACHE_DIR``, else :func:`default_dir`), or leave it off when ``enabled`` is
    False (default: from ``JAXHAND_CACHE``). Returns the cache folder in use, ``None`` when
    off. When the user configured JAX's cache themselves and neither argument is given,
    nothing is changed and JAX's folder is returned.

    Call it before the first compile of the process: JAX reads the setting once, at its
    first compile (``jaxhand`` calls it at import). A later call resets JAX's cache handle
    so the new setting applies to the compiles that follow.
    """
    explicit = directory is not None or enabled is not None
    if not explicit and _user_configured_jax():
        return cache_dir()
    if enabled is None:
        enabled = not switched_off("JAXHAND_CACHE")
    if not enabled:
        _apply(None)
        return None
    path = Path(directory or os.environ.get("JAXHAND_CACHE_DIR") or default_dir()).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # an unwritable home must not stop jaxhand: run uncached
        _apply(None)
        return None
    _apply(path)
    return path


def _apply(path: Path | None) -> None:
    jax.config.update("jax_compilation_cache_dir", None if path is None else str(path))
    if path is not None:
        jax.config.update("jax_enable_compilation_cache", True)
        for name, value in (("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S),
                            ("jax_persistent_cache_min_entry_size_bytes", MIN_ENTRY_SIZE_BYTES)):
            if not os.environ.get(name.upper()):  # a threshold the user set is theirs
                jax.config.update(name, value)
    compilation_cache.reset_cache()


def cache_dir() -> Path | None:
    """The folder JAX's persistent compilation cache uses now, ``None`` when it is off."""
    d = jax.config.jax_compilation_cache_dir
    return Path(d) if d and jax.config.jax_enable_compilation_cache else None
