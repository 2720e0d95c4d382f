"""How often JAX traced a function: the check behind "no recompilation per call for the
same shapes".

What it holds: :func:`trace_count`, read from JAX's public monitoring events (one
``/jax/core/compile/jaxpr_trace_duration`` event per trace, tagged with the traced
function's name), so no jitted function has to count its own traces with a side effect.
The listener is registered on the first call; traces before it are not counted, which is
why callers compare two readings. It does not hold timing or profiling.
"""

from __future__ import annotations

import collections
import threading

from jax import monitoring

__all__ = ["trace_count"]

_EVENT = "/jax/core/compile/jaxpr_trace_duration"
_lock = threading.Lock()
_counts: collections.Counter | None = None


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
