"""Many frames at once: either method over a batch of fields, start poses and coverage data.

``fit_batch`` runs the same computation as :func:`jaxhand.fit.fit_paper` /
:func:`jaxhand.fit.fit_lm` per frame, in one of two ways:

* ``"loop"``: one jitted call per frame (the per-frame fitters themselves);
* ``"vmap"``: one jitted ``jax.vmap`` of the method's core (:func:`vmapped_core`) over the
  batch, the batch padded (copies of its last frame) to a fixed size that is a multiple of
  the devices and placed with a ``NamedSharding`` over a 1-D mesh of the local devices, so
  the lanes run in parallel on an accelerator (or several) and every chunk of one size
  reuses one program.

``"auto"`` loops on the CPU and vmaps elsewhere. On 2 CPU cores the vmapped solve was
slower than the loop (docs/sweeps.md, ``benchmarks/sweep.py``): the cores get no
parallelism from the batch axis that they do not already get from a frame's vertices, and
under ``vmap`` the solver's data-dependent branches become selects that compute both sides.
Both fitters are fixed-length scans whose finished frames repeat their final state, so no
lane of a batch changes its result by waiting for a slower one.

What it holds: :func:`fit_batch`, :func:`vmapped_core`, :func:`auto_batch_mode` and the
input checks. The result type (:class:`BatchFitResult`) is in :mod:`jaxhand.fit.result`;
the per-frame cores are :func:`jaxhand.fit.paper.paper_core` and
:func:`jaxhand.fit.lm.lm_core`.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..cpu_options import top_level_jit
from ..errors import FitError
from ..hand import N_DOF, HandModel
from ..parallel import thread_map
from .coverage import empty_coverage
from .lm import fit_lm, lm_core
from .paper import fit_paper, paper_core
from .result import BatchFitResult
from .settings import FitSettings, LMSettings, PaperSettings, needs_coverage

__all__ = ["BATCH_MODES", "BatchFitResult", "fit_batch", "auto_batch_mode", "vmapped_core", "stack_frames"]

BATCH_MODES = ("auto", "loop", "vmap")


def auto_batch_mode(backend: str | None = None) -> str:
    """What ``mode="auto"`` resolves to: ``"loop"`` on the CPU, ``"vmap"`` elsewhere."""
    return "loop" if (backend or jax.default_backend()) == "cpu" else "vmap"


def _method_settings(settings):
    if isinstance(settings, FitSettings):
        return settings.method, (settings.paper if settings.method == "paper" else settings.lm)
    if isinstance(settings, PaperSettings):
        return "paper", settings
    if isinstance(settings, LMSettings):
        return "lm", settings
    raise FitError(f"fit_batch: settings must be FitSettings, PaperSettings or LMSettings, got {type(settings).__name__}")


def stack_frames(trees):
    """Per-frame pytrees (fields, coverage data) stacked on a leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _same_layout(trees):
    """Raise ``ValueError`` unless the pytrees share their structure (static fields
    included) and every leaf's shape and dtype: what :func:`stack_frames` needs."""
    leaves0, td0 = jax.tree.flatten(trees[0])
    for k, t in enumerate(trees[1:], start=1):
        leaves, td = jax.tree.flatten(t)
        if td != td0:
            raise ValueError(f"item {k} has another structure or static settings than item 0")
        for a, b in zip(leaves0, leaves):
            if np.shape(a) != np.shape(b) or jnp.result_type(a) != jnp.result_type(b):
                raise ValueError(f"item {k} has a leaf of shape {np.shape(b)} where item 0 has {np.shape(a)}")


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _batched(items, kind: str, ndim: int, leaf, stack: bool = True):
    """A sequence of per-frame pytrees or one stacked pytree -> (stacked, n). ``stack``
    false (the loop, which fits a list's frames as they are): a list is checked as the
    stack would check it, but not copied into one, and ``None`` stands for the stack."""
    if isinstance(items, (list, tuple)):
        if not items:
            raise FitError(f"fit_batch: no {kind}s given")
        try:
            if not stack:
                _same_layout(items)
                return None, len(items)
            st = stack_frames(list(items))
        except (ValueError, TypeError) as e:
            raise FitError(f"fit_batch: the {kind}s must share one shape and static settings "
                           f"(same level, workspace and number of views): {e}") from None
        return st, len(items)
    arr = getattr(items, leaf, None)
    if arr is None or arr.ndim != ndim + 1:
        raise FitError(f"fit_batch: {kind}s must be a list of {kind}s or one {kind} stacked on a leading "
                       f"batch axis ({leaf} of {ndim + 1} dims), got "
                       f"{type(items).__name__}{'' if arr is None else f' with {leaf} of shape {arr.shape}'}")
    return items, int(arr.shape[0])


def _pad(tree, B: int):
    """``tree`` (leading axis n) padded to ``B`` with copies of its last frame."""
    def one(x):
        n = x.shape[0]
        if n == B:
            return x
        return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (B - n,) + x.shape[1:])])
    return jax.tree.map(one, tree)


def _place(tree, n_dev: int, spec: PartitionSpec):
    """``tree`` on a 1-D mesh of ``n_dev`` local devices: split along the batch axis
    (``PartitionSpec("batch")``) or replicated (``PartitionSpec()``)."""
    if n_dev <= 1:
        return tree
    mesh = Mesh(np.array(jax.local_devices()[:n_dev]), ("batch",))
    return jax.device_put(tree, NamedSharding(mesh, spec))


@top_level_jit(static_argnames=("method", "settings"))
def vmapped_core(model, fields, poses, coverages, *, method: str, settings):
    """The method's per-frame core (:func:`~jaxhand.fit.paper.paper_core` or
    :func:`~jaxhand.fit.lm.lm_core`) vmapped over stacked ``fields``, ``poses`` (B, 31)
    and ``coverages`` (ignored by ``paper``), one ``model`` for all; its outputs stacked."""
    def one(field, p0, cov):
        if method == "paper":
            return paper_core(model, field, p0, settings)
        return lm_core(model, field, p0, cov, settings)

    return jax.vmap(one)(fields, poses, coverages)


def _loop(model, fields, F, P0, coverages, C, method, ms, need_cov) -> BatchFitResult:
    def one(i):
        f = fields[i] if isinstance(fields, (list, tuple)) else _take(F, i)
        if method == "paper":
            r = fit_paper(model, f, P0[i], ms)
        else:
            cov = (coverages[i] if isinstance(coverages, (list, tuple)) else _take(C, i)) if need_cov else None
            r = fit_lm(model, f, P0[i], ms, coverage=cov)
        jax.block_until_ready(r.pose)
        return r

    # The frames side by side on the CPU's threads (each fit is what it is alone).
    first = fields[0] if isinstance(fields, (list, tuple)) else F
    rs = thread_map(one, range(len(P0)), key=("fit_batch", method, ms, jax.tree.structure(first),
                                              first.sdf.shape[-3:]))
    st = lambda a: jnp.stack([getattr(r, a) for r in rs])  # noqa: E731
    return BatchFitResult(st("pose"), st("trace_pose"), st("trace_cost"), st("trace_inside"), st("iterations"),
                          jnp.asarray([r.status == "converged" for r in rs]), jnp.asarray([r.ok for r in rs]),
                          method=method, mode="loop", batch_size=1, n_devices=1)


def _vmap(model, F, P0, C, n, method, ms, devices: int, pad_to: int) -> BatchFitResult:
    n_local = len(jax.local_devices())
    n_dev = min(devices or n_local, n_local)
    if n_dev < 1:
        raise FitError(f"fit_batch: devices must be >= 0, got {devices}")
    B = -(-max(int(pad_to), n) // n_dev) * n_dev
    if C is None:
        C = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), empty_coverage())
    else:
        C = _pad(C, B)
    split = PartitionSpec("batch")
    pose, tp, tc, tr, it, done, ok = vmapped_core(
        _place(model, n_dev, PartitionSpec()), _place(_pad(F, B), n_dev, split), _place(_pad(P0, B), n_dev, split),
        _place(C, n_dev, split), method=method, settings=ms)
    used = len(pose.sharding.device_set)  # what the batch actually ran on
    cut = lambda x: x[:n]  # noqa: E731
    return BatchFitResult(cut(pose), cut(tp), cut(tc), cut(tr), cut(it), cut(done), cut(ok),
                          method=method, mode="vmap", batch_size=B, n_devices=used)


def fit_batch(model: HandModel, fields, init_poses, coverages=None, settings=None, *, mode: str = "auto",
              devices: int = 0, pad_to: int = 0) -> BatchFitResult:
    """Fit ``B`` frames by one method; frame ``i`` gives what the per-frame fitter gives
    for ``(fields[i], init_poses[i], coverages[i])``.

    ``fields``: a list of :class:`Field` (one level and workspace) or one ``Field`` stacked
    on a leading axis (``sdf`` (B, C, C, C), as ``build_field`` of a ``carve_batch``
    model); ``init_poses`` (B, 31); ``coverages``: a list of :class:`Coverage`
    (:func:`make_coverage`) or one stacked, required by ``lm`` with the full objective and
    ``w_cover > 0``, else ignored; ``settings``: :class:`FitSettings` (its method and that
    method's settings), :class:`PaperSettings` or :class:`LMSettings` (default:
    ``LMSettings()``). ``mode``: ``"loop"``, ``"vmap"`` or ``"auto"``
    (:func:`auto_batch_mode`). For ``vmap``: ``devices`` local devices the batch is sharded
    over (0 = all), ``pad_to`` a batch size to pad to (so chunks of different sizes share
    one compiled program); the padding is removed from the result.
    """
    method, ms = _method_settings(LMSettings() if settings is None else settings)
    if mode not in BATCH_MODES:
        raise FitError(f"fit_batch: mode must be one of {BATCH_MODES}, got {mode!r}")
    mode = auto_batch_mode() if mode == "auto" else mode
    F, n = _batched(fields, "field", 3, "sdf", stack=mode != "loop")
    p = np.asarray(init_poses)
    if p.shape != (n, N_DOF):
        raise FitError(f"fit_batch: init_poses must have shape ({n}, {N_DOF}) (one start per field), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise FitError(f"fit_batch: init_poses has NaN/inf in frames {sorted({int(i) for i in np.nonzero(~np.isfinite(p))[0]})}")
    P0 = jnp.asarray(p, jnp.float32)
    need_cov = needs_coverage(method, ms)
    C = None
    if need_cov:
        if coverages is None:
            raise FitError("fit_batch: lm's coverage term needs `coverages` (make_coverage per frame), "
                           "or set w_cover=0 / objective='paper'")
        C, nc = _batched(coverages, "coverage", 3, "points", stack=mode != "loop")
        if nc != n:
            raise FitError(f"fit_batch: {nc} coverages for {n} fields")
    if mode == "loop":
        return _loop(model, fields, F, P0, coverages, C, method, ms, need_cov)
    return _vmap(model, F, P0, C, n, method, ms, devices, pad_to)
