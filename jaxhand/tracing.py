"""How often JAX traced a function: the check behind "no recompilation per call for the
same shapes".

What it holds: :func:`is_traced` (whether a value is a tracer: the code runs inside
``jit`` / ``vmap`` / ``grad``, not eagerly), :func:`f32` (host data as a float32 JAX array
without an eager device conversion, which is a program of its own) and
:func:`trace_count`, read from JAX's public monitoring events (one
``/jax/core/compile/jaxpr_trace_duration`` event per trace, tagged with the traced
function's name), so no jitted function has to count its own traces with a side effect.
The listener is registered on the first call; traces before it are not counted, which is
why callers compare two readings. It does not hold timing or profiling.
"""

from __future__ import annotations

import collections
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

__all__ = ["is_traced", "any_traced", "f32", "trace_count"]

_EVENT = "/jax/core/compile/jaxpr_trace_duration"
_lock = threading.Lock()
_counts: collections.Counter | None = None


def is_traced(x) -> bool:
    """Whether ``x`` is a JAX tracer (an abstract value inside a transformation)."""
    return isinstance(x, jax.core.Tracer)


def any_traced(args, kwargs) -> bool:
    """Whether a leaf of a call's arguments is a tracer (the call is inside a trace)."""
    return any(map(is_traced, jax.tree.leaves((args, kwargs))))


def f32(a):
    """``a`` as a float32 JAX array. Host data (NumPy arrays, lists, numbers) is cast by
    NumPy and transferred with ``jax.device_put``, which runs no program: ``jnp.asarray``
    of host data runs an eager ``convert_element_type`` (float64 data) or ``stage`` (float32
    data) on the device, a small program that each new shape traces, lowers and looks up in
    the compilation cache (about 10 ms each, 17 of them in the README command's second run).
    Both round to nearest, so the values are the same. JAX arrays and tracers are converted
    by JAX."""
    if isinstance(a, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(a, jnp.float32)
    return jax.device_put(np.asarray(a, np.float32))


def _listen(event: str, duration: float, **kw):
    if event == _EVENT and _counts is not None:
        with _lock:
            _counts[kw.get("fun_name", "")] += 1


def trace_count(fun_name: str) -> int:
    """How many times a function named ``fun_name`` (its ``__name__``) has been traced for
    ``jax.jit`` since the first call of :func:`trace_count` in this process."""
    global _counts
    with _lock:
        if _counts is None:
            _counts = collections.Counter()
            monitoring.register_event_duration_secs_listener(_listen)
        return _counts[fun_name]
