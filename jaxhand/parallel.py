"""Independent fits side by side on the CPU's cores.

XLA runs one small compiled program (an LM solve of a few thousand residuals) on one core,
and JAX releases the interpreter lock while it runs. So a fit's independent solves (its
start hypotheses, the located starts of a frame) finish sooner when two or more threads
dispatch them: on the 2-core development machine, 7 start hypotheses took 52-62 ms on two
threads against 86-96 ms one after the other (docs/speed.md). Every solve computes what it
computes alone, and the callers combine the results in the items' order, so a fit is the
same, bit for bit, with any number of threads (tested).

What it holds: :func:`thread_map` (``map`` over the caller's thread and a shared pool;
nested calls share it), :func:`workers` and :func:`threads` (a ``with`` block that sets the
count). ``JAXHAND_THREADS=N`` sets the default count
(``1`` = off; unset: the machine's cores, at most 4).
"""

from __future__ import annotations

import contextlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor

from .errors import JaxhandError

__all__ = ["thread_map", "workers", "threads", "MAX_DEFAULT_WORKERS"]

#: The default's cap: more threads than start hypotheses gain nothing, and each holds
#: its solve's buffers.
MAX_DEFAULT_WORKERS = 4

_lock = threading.Lock()
_pools: dict = {}
_override: int | None = None
_warm: set = set()


def _from_environment() -> int:
    raw = os.environ.get("JAXHAND_THREADS", "").strip()
    if not raw:
        return max(1, min(os.cpu_count() or 1, MAX_DEFAULT_WORKERS))
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise JaxhandError(f"JAXHAND_THREADS must be a whole number >= 1 (1 = one thread), got {raw!r}")
    return n


def workers() -> int:
    """The number of threads :func:`thread_map` runs its items on (the caller's among them)."""
    return _override if _override is not None else _from_environment()


@contextlib.contextmanager
def threads(n: int):
    """Within the block, :func:`thread_map` uses ``n`` threads (1 = one after the other),
    whatever ``JAXHAND_THREADS`` says (for benchmarks and tests)."""
    global _override
    if int(n) < 1:
        raise JaxhandError(f"threads(n): n must be >= 1, got {n!r}")
    before, _override = _override, int(n)
    try:
        yield
    finally:
        _override = before


def _executor(n: int) -> ThreadPoolExecutor:
    """The pool of ``n`` threads (made on first use, kept for the process)."""
    with _lock:
        if n not in _pools:
            _pools[n] = ThreadPoolExecutor(n, thread_name_prefix=f"jaxhand-{n}")
        return _pools[n]


def thread_map(fn, items, *, key=None) -> list:
    """``[fn(item) for item in items]``, the items spread over :func:`workers` threads:
    the caller's and ``workers() - 1`` pool threads.

    The caller runs items itself: it takes the first, then every item no pool thread has
    started, and only then waits for the ones running. So a ``thread_map`` inside an item
    (a fit's hypotheses inside one of a frame's starts) never waits on work that nobody
    runs, and its items go to a pool thread as soon as one is free.

    ``key`` (hashable) names what ``fn`` compiles: the first call with a new key runs its
    first item alone, so that its programs compile once (two threads would each compile
    them), and the rest side by side. An exception of any item is raised here."""
    items = list(items)
    n = min(workers(), len(items))
    if n <= 1:
        return [fn(x) for x in items]
    out = [None] * len(items)
    begin = 0
    if key is not None and key not in _warm:
        out[0] = fn(items[0])
        begin = 1
        with _lock:
            _warm.add(key)
    pool = _executor(workers() - 1)  # one pool per count: nested maps share it
    futures = {i: pool.submit(fn, items[i]) for i in range(begin + 1, len(items))}
    try:
        if begin < len(items):
            out[begin] = fn(items[begin])
        for i, f in futures.items():  # what no pool thread has started, the caller runs
            if f.cancel():
                out[i] = fn(items[i])
        for i, f in futures.items():
            if not f.cancelled():
                out[i] = f.result()
    except BaseException:  # an item failed, or an interrupt: what has not started never does
        for f in futures.values():
            f.cancel()
        raise
    return out
