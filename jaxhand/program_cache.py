"""Traced programs kept on disk, so that a second process skips tracing and lowering.

JAX's persistent compilation cache (:mod:`jaxhand.compile_cache`) keeps what the XLA
backend compiled, but every process still traces the Python into a jaxpr and lowers it to
StableHLO before it can look the compiled program up: in the README command's second run
that was ~4 s of tracing and ~3 s of lowering on a 2-core CPU. :func:`cached_jit` is
``jax.jit`` with an on-disk level above it: the first eager call with a new signature
exports the function (``jax.export``: its lowered StableHLO), writes that beside the
compilation cache (``<cache folder>/programs``) and runs it; a later process with the same
signature reads the file instead of tracing, and XLA finds the compiled program in the
compilation cache.

A signature is the function's module and name, the static arguments, the structure of the
dynamic arguments (pytree node types and their static fields, digested so the digest is
the same in every process), their shapes and dtypes, the backend, the versions of jax,
jaxlib, equinox, lineax, optimistix and numpy, and a digest of jaxhand's own source files:
an edit anywhere in the package makes every stored program unused (old files are then
never read; the folder may be deleted at any time).

What it holds: :func:`cached_jit`, :func:`programs_dir` and :func:`stats` (how many
programs this process loaded, exported or ran through the plain ``jax.jit``). It is off
when the compilation cache is (``JAXHAND_CACHE=off``) or ``JAXHAND_PROGRAMS=off``. Called
with tracers (inside another ``jit``, under ``vmap`` or ``grad``) a :func:`cached_jit`
function is the plain ``jax.jit`` one; so is it for a signature whose static fields cannot
be digested stably, whose outputs are not (nested tuples / lists of) arrays, or whose export
fails: never an error of its own.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import importlib.metadata
import inspect
import json
import threading
from pathlib import Path

import jax
import numpy as np
from jax import export

from .compile_cache import cache_dir, switched_off
from .cpu_options import lazy_jit, top_level_jit
from .files import write_bytes_atomic
from .tracing import any_traced, is_traced

try:  # to give back uncommitted outputs (see _uncommitted)
    from jax._src.array import ArrayImpl
except ImportError:  # another JAX layout: outputs stay committed
    ArrayImpl = None

__all__ = ["cached_jit", "programs_dir", "stats"]

_PACKAGES = ("jax", "jaxlib", "equinox", "lineax", "optimistix", "numpy")
_lock = threading.Lock()
_stats: collections.Counter = collections.Counter()


def programs_dir() -> Path | None:
    """The folder traced programs are kept in: ``programs`` in the compilation cache's
    folder; ``None`` when the compilation cache or ``JAXHAND_PROGRAMS`` is off."""
    if switched_off("JAXHAND_PROGRAMS"):
        return None
    d = cache_dir()
    return None if d is None else d / "programs"


def stats() -> dict:
    """Counts of this process: ``loaded`` (programs read from disk), ``exported`` (traced,
    written), ``plain`` (calls run by the plain ``jax.jit``: the store off, or a signature
    it cannot keep; calls under a trace are not counted)."""
    with _lock:
        return {k: _stats[k] for k in ("loaded", "exported", "plain")}


@functools.lru_cache(maxsize=1)
def _environment_digest() -> str:
    h = hashlib.sha256()
    for name in _PACKAGES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)};".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=?;".encode())
    h.update(jax.default_backend().encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


class _Unstable(Exception):
    """A value whose digest could differ between processes (or cannot be taken)."""


def _digest(obj, h) -> None:
    """Feed a process-independent description of ``obj`` into ``h``. Attributes with a
    leading underscore are caches (e.g. a stored ``hash()``, which Python salts per
    process) and are left out."""
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    elif isinstance(obj, (tuple, list)):
        h.update(f"{type(obj).__name__}[{len(obj)}:".encode())
        for x in obj:
            _digest(x, h)
        h.update(b"]")
    elif isinstance(obj, dict):
        h.update(f"dict[{len(obj)}:".encode())
        for k in sorted(obj, key=repr):
            _digest(k, h)
            _digest(obj[k], h)
        h.update(b"]")
    elif isinstance(obj, (set, frozenset)):
        parts = sorted(_hexdigest(x) for x in obj)
        h.update(f"set[{','.join(parts)}]".encode())
    elif isinstance(obj, (np.ndarray, np.generic)):
        a = np.asarray(obj)
        h.update(f"ndarray:{a.dtype.str}:{a.shape}:".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    elif isinstance(obj, type):
        h.update(f"type:{obj.__module__}.{obj.__qualname__};".encode())
    elif callable(obj):
        raise _Unstable(f"a callable in a static field: {obj!r}")
    else:
        t = type(obj)
        h.update(f"obj:{t.__module__}.{t.__qualname__}(".encode())
        if dataclasses.is_dataclass(obj):
            names = [f.name for f in dataclasses.fields(obj)]
        else:
            names = sorted(set(getattr(obj, "__dict__", {})) | set(getattr(t, "__slots__", ())))
        for name in names:
            if not name.startswith("_"):
                h.update(name.encode())
                _digest(getattr(obj, name), h)
        h.update(b")")


def _hexdigest(obj) -> str:
    h = hashlib.sha256()
    _digest(obj, h)
    return h.hexdigest()


def _digest_treedef(td, h) -> None:
    data = td.node_data()
    if data is None:
        h.update(b"*")
        return
    typ, aux = data
    h.update(f"node:{typ.__module__}.{typ.__qualname__}:".encode())
    _digest(aux, h)
    children = td.children()
    h.update(f"[{len(children)}:".encode())
    for child in children:
        _digest_treedef(child, h)
    h.update(b"]")


def _encode_out(td):
    """A JSON description of an output structure made of tuples, lists and arrays."""
    data = td.node_data()
    if data is None:
        return None
    typ = data[0]
    if typ not in (tuple, list):
        raise _Unstable(f"an output of type {typ.__qualname__}")
    return ["tuple" if typ is tuple else "list", [_encode_out(c) for c in td.children()]]


def _decode_out(spec):
    if spec is None:
        return jax.tree.structure(0)
    kind, children = spec
    example = [jax.tree.unflatten(td, [0] * td.num_leaves) for td in map(_decode_out, children)]
    return jax.tree.structure(tuple(example) if kind == "tuple" else example)


def _host(x) -> np.ndarray:
    """A leaf that is not a JAX array (a Python number, a NumPy array) as a NumPy array of
    the dtype JAX would give it. Weak types are left out of a signature: an exported
    program's outputs come back strongly typed, so the same call would otherwise have two."""
    a = np.asarray(x)
    return a.astype(jax.dtypes.canonicalize_dtype(a.dtype), copy=False)


def _uncommitted(x):
    """``x`` as an uncommitted array (placed on its device, free to move), as the plain
    ``jax.jit`` returns from uncommitted arguments. An exported program's outputs come back
    committed, and a committed argument is a new signature to every ``jax.jit`` that gets
    it: each would be traced and compiled again (a calibration's joint solve fed the poses
    of the fits between its rounds was compiled twice). ``x`` itself where this JAX has no
    such constructor."""
    try:
        return ArrayImpl(x.aval, x.sharding, x._arrays, committed=False, _skip_checks=True)
    except Exception:  # a JAX without it: committed, still correct
        return x


class _Runner:
    """One signature's program: the exported module run through ``jax.jit``; its outputs
    committed to a device only when an argument was (as the plain ``jax.jit``'s)."""

    def __init__(self, exported, out_td, jit_kwargs, name="call"):
        def run(*leaves):
            return exported.call(*leaves)

        run.__name__ = f"stored_{name}"  # JAX's compile logs and events name it (not ``call``)
        self._call = jax.jit(run, **jit_kwargs)
        self._out_td = out_td

    def __call__(self, leaves):
        out = self._call(*leaves)
        if not any(getattr(x, "committed", False) for x in leaves):  # NumPy leaves: not placed
            out = [_uncommitted(y) for y in out]
        return jax.tree.unflatten(self._out_td, out)


def cached_jit(fun=None, *, static_argnames=(), cpu_options=None, **jit_kwargs):
    """``jax.jit(fun, static_argnames=..., **jit_kwargs)`` whose eager calls keep the traced
    program on disk (see the module docstring); usable as a decorator, with or without
    arguments. ``cpu_options``: XLA options its eager calls compile with on the CPU
    (``jaxhand.cpu_options.jit_kwargs``; a call inside a trace is inlined plainly, as JAX
    allows compiler options on a top-level ``jit`` only). The returned function has the
    eager jitted function's ``trace`` / ``lower``."""
    if fun is None:
        return functools.partial(cached_jit, static_argnames=static_argnames, cpu_options=cpu_options,
                                 **jit_kwargs)
    static = tuple([static_argnames] if isinstance(static_argnames, str) else static_argnames)
    nested = jax.jit(fun, static_argnames=static, **jit_kwargs)
    if cpu_options:
        eager = lazy_jit(fun, cpu_options, static_argnames=static, **jit_kwargs)
    else:
        eager = lambda: (nested, {})  # noqa: E731
    sig = inspect.signature(fun)
    names = [n for n, p in sig.parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    if len(names) != len(sig.parameters):  # *args / **kwargs: not bound by name
        return nested if not cpu_options else top_level_jit(fun, options=cpu_options, static_argnames=static,
                                                            **jit_kwargs)
    n_positional = sum(p.kind is p.POSITIONAL_OR_KEYWORD for p in sig.parameters.values())
    defaults = {n: p.default for n, p in sig.parameters.items() if p.default is not p.empty}
    dyn_names = tuple(n for n in names if n not in static)
    runners: dict = {}

    @functools.wraps(fun)
    def call(*args, **kwargs):
        where = programs_dir()
        jitted, extra = eager()
        if where is None or len(args) > n_positional or not set(kwargs) <= set(names):
            return nested(*args, **kwargs) if any_traced(args, kwargs) else _plain(jitted, args, kwargs)
        given = {**defaults, **dict(zip(names, args)), **kwargs}
        if len(given) != len(names):  # a missing argument: jit's own error
            return jitted(*args, **kwargs)
        leaves, in_td = jax.tree.flatten(tuple(given[n] for n in dyn_names))
        if any(map(is_traced, leaves)):
            return nested(*args, **kwargs)
        leaves = [x if isinstance(x, jax.Array) else _host(x) for x in leaves]
        statics = tuple((n, given[n]) for n in names if n in static)
        key = (in_td, tuple((x.shape, x.dtype) for x in leaves), statics)
        runner = runners.get(key)
        if runner is None:
            avals = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves)
            runner = runners[key] = _runner(fun, where, dyn_names, dict(statics), in_td, avals,
                                            {**jit_kwargs, **extra})
        if runner is False:
            return _plain(jitted, args, kwargs)
        return runner(leaves)

    call.trace = lambda *a, **k: eager()[0].trace(*a, **k)
    call.lower = lambda *a, **k: eager()[0].lower(*a, **k)
    call.jitted = nested
    return call


def _plain(jitted, args, kwargs):
    with _lock:
        _stats["plain"] += 1
    return jitted(*args, **kwargs)


def _runner(fun, where: Path, dyn_names, statics: dict, in_td, avals, jit_kwargs):
    """The program of one signature, loaded or exported; ``False``: run it plainly."""
    h = hashlib.sha256()
    h.update(f"{fun.__module__}.{fun.__qualname__};{_environment_digest()};".encode())
    try:
        _digest_treedef(in_td, h)
        _digest(sorted(statics.items()), h)
    except _Unstable:
        return False
    h.update(repr([(a.shape, a.dtype.str) for a in avals]).encode())
    path = where / f"{fun.__name__}-{h.hexdigest()[:40]}.jaxexport"
    if path.is_file():
        try:
            head, payload = path.read_bytes().split(b"\n", 1)
            runner = _Runner(export.deserialize(bytearray(payload)), _decode_out(json.loads(head)["out"]), jit_kwargs,
                             fun.__name__)
            with _lock:
                _stats["loaded"] += 1
            return runner
        except Exception:  # a damaged or foreign file: export again over it
            pass
    out_tds = []

    def flat(*leaves):
        out = fun(**dict(zip(dyn_names, jax.tree.unflatten(in_td, leaves))), **statics)
        out_leaves, out_td = jax.tree.flatten(out)
        out_tds.append(out_td)
        return out_leaves

    flat.__name__ = fun.__name__  # JAX's trace events and logs name the function

    try:
        exported = export.export(jax.jit(flat, **jit_kwargs))(*avals)
        spec = _encode_out(out_tds[-1])
        payload = exported.serialize()
    except Exception:  # not exportable (or its outputs not storable): the plain jit
        return False
    head = json.dumps({"function": f"{fun.__module__}.{fun.__qualname__}", "out": spec}).encode()
    try:
        write_bytes_atomic(path, head + b"\n" + bytes(payload))
    except OSError:
        pass
    with _lock:
        _stats["exported"] += 1
    return _Runner(exported, out_tds[-1], jit_kwargs, fun.__name__)
