"""XLA compile options for jaxhand's programs on the CPU, where this jaxlib accepts them.

What it holds: :data:`FITTER_OPTIONS` (the fitters' programs: the LM solve and its rounds,
the start hypotheses, the literal fit, the batched cores; and the small ones around them:
the skinning for rendering, the crop centre, fingertips, a profile's reshape),
:data:`VOXEL_OPTIONS` (the carving cores and the field build), :func:`jit_kwargs`, the
``jax.jit`` keyword arguments that give a set of options on the CPU backend and nothing
elsewhere, or where this jaxlib refuses them (checked once per set on a tiny program), and
:func:`lazy_jit` (such a ``jit`` made on first use) and
:func:`top_level_jit`: JAX accepts compiler options on a top-level ``jit`` only, so a
function that is also called inside other programs compiles with the options when it is
called eagerly and traces plainly (inlined into its caller's program) otherwise.
``jaxhand.program_cache.cached_jit`` takes a set too (``cpu_options=``).

Why the fitters compile with XLA's classic loop emitters (``xla_cpu_use_fusion_emitters``
off), by measurement on the 2-core target (docs/speed.md, each against the other in one
process): the LM programs compile 30-40 % faster, most of a first run's wait, and run 0-13 %
slower a step; the literal fit compiles 40 % faster and runs 2.2x faster. The shape
calibration's joint solve keeps XLA's default options: with the classic emitters it compiled
~25 % faster but converged elsewhere on two of the six procedural hands of
``benchmarks/foreign.py`` (their calibrated fingertip means 2.7 -> 5.5 and 4.1 -> 5.5 mm;
docs/speed.md). The voxel stages add two options (below). Other backends (a GPU) compile
as JAX does. ``JAXHAND_CPU_OPTIONS=off`` compiles every jaxhand program as JAX does (a long sweep
or tracking run may prefer the LM's few percent; the carving cores then lose theirs).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .compile_cache import switched_off
from .tracing import any_traced

__all__ = ["FITTER_OPTIONS", "VOXEL_OPTIONS", "jit_kwargs", "lazy_jit", "top_level_jit", "materialise"]

FITTER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

VOXEL_OPTIONS = {**FITTER_OPTIONS, "xla_cpu_enable_fast_min_max": True, "xla_cpu_prefer_vector_width": 512}
"""The carving cores' and the field build's options (measured on the 2-core target): the
classic loop emitters vectorise the carve's corner-grid windows better than the fusion
emitters (level 8 carve 5.4 -> 3.5 ms) and compile the field build 35-45 % faster (level 7
~2.3 -> ~1.5 s, level 8 ~4.3 -> ~2.9 s) with the same values bit for bit and about the same
run time (docs/speed.md); min/max need no NaN propagation (every value is finite); 512-bit
vectors."""


@functools.lru_cache(maxsize=8)
def _accepted(items: tuple) -> dict | None:
    if jax.default_backend() != "cpu":
        return None
    options = dict(items)
    try:
        jax.jit(lambda x: jnp.minimum(x, 1.0), compiler_options=options).lower(
            jax.ShapeDtypeStruct((8,), jnp.float32)).compile()  # compiled, not run: no eager programs around it
        return options
    except Exception:  # an option this jaxlib does not know: plain compilation
        return None


def jit_kwargs(options: dict) -> dict:
    """``{"compiler_options": options}`` where the backend is the CPU and this jaxlib
    accepts ``options``; ``{}`` otherwise, or where ``JAXHAND_CPU_OPTIONS`` is off (read
    when a program is first made)."""
    if switched_off("JAXHAND_CPU_OPTIONS"):
        return {}
    opts = _accepted(tuple(sorted(options.items())))
    return {"compiler_options": opts} if opts else {}


def lazy_jit(fun, options: dict, **jit_kw):
    """A function of no arguments that returns ``(jax.jit(fun, **jit_kw, **extra), extra)``,
    ``extra`` being :func:`jit_kwargs` of ``options``; made on its first call, not here.
    (The check of the options starts JAX's backend, which must not happen when a module is
    imported: a multi-process sweep calls ``jax.distributed.initialize`` first.)"""

    @functools.lru_cache(maxsize=1)
    def make():
        extra = jit_kwargs(options)
        return jax.jit(fun, **jit_kw, **extra), extra

    return make


def top_level_jit(fun=None, *, options: dict = FITTER_OPTIONS, **jit_kw):
    """``jax.jit(fun, **jit_kw)`` that compiles with ``options`` (:func:`jit_kwargs`) when
    called eagerly, and is the plain ``jax.jit`` under a trace (where JAX refuses compiler
    options); usable as a decorator. It has the eager function's ``lower`` and ``trace``."""
    if fun is None:
        return functools.partial(top_level_jit, options=options, **jit_kw)
    plain = jax.jit(fun, **jit_kw)
    eager = lazy_jit(fun, options, **jit_kw)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        return (plain if any_traced(args, kwargs) else eager()[0])(*args, **kwargs)

    call.lower = lambda *a, **k: eager()[0].lower(*a, **k)
    call.trace = lambda *a, **k: eager()[0].trace(*a, **k)
    return call


def materialise(pred, f, *args):
    """``f(*args)`` computed into buffers of its own: the branch of a conditional is a
    fusion boundary, and ``pred`` is true at run time but unknown to the compiler (e.g.
    ``origin[0] == origin[0]`` of a finite origin; the other branch gives zeros). XLA's CPU
    backend otherwise fuses cheap-looking producers into each consumer and recomputes them
    per element there: the carve's projection for each of four look-ups, a distance
    transform pass's 2 W + 1 shifted reads, the field's sampling for each of 21 bones. An
    optimization barrier does not serve: it is removed before fusion on the CPU."""
    zeros = lambda *a: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(f, *a))  # noqa: E731
    return jax.lax.cond(pred, f, zeros, *args)
