"""Many frames at once: either method over a batch of fields, start poses and coverage data.

``fit_batch`` runs the same computation as :func:`jaxhand.fit.fit_paper` /
:func:`jaxhand.fit.fit_lm` per frame, in one of two ways:

* ``"loop"``: one jitted call per frame (the per-frame fitters themselves);
* ``"vmap"``: one jitted ``jax.vmap`` of the method's core over the batch, the batch padded
  (copies of its last frame) to a fixed size that is a multiple of the devices and placed
  with a ``NamedSharding`` over a 1-D mesh of the local devices, so the lanes run in
  parallel on an accelerator (or several) and every chunk of one size reuses one program.

``"auto"`` loops on the CPU and vmaps elsewhere. On 2 CPU cores the vmapped solve was
slower than the loop (docs/sweeps.md, ``benchmarks/sweep.py``): the cores get no
parallelism from the batch axis that they do not already get from a frame's vertices, and
under ``vmap`` the solver's data-dependent branches become selects that compute both sides.
Both fitters are fixed-length scans whose finished frames repeat their final state, so no
lane of a batch changes its result by waiting for a slower one.
"""

from __future__ import annotations

import collections
import functools
from typing import Any, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import FitError
from ..field import Field
from ..hand import N_DOF, HandModel
from .common import FitResult, LMSettings, PaperSettings

__all__ = ["BATCH_MODES", "BatchFitResult", "fit_batch", "auto_batch_mode"]

BATCH_MODES = ("auto", "loop", "vmap")

#: Traces of the vmapped cores per method (a test checks that one shape traces once).
_TRACES: collections.Counter = collections.Counter()


class BatchFitResult(eqx.Module):
    """Stacked outcome of :func:`fit_batch` for ``B`` frames (the padding removed).

    ``pose`` (B, 31) radians/mm; ``trace_pose`` (B, T, 31), ``trace_cost`` (B, T),
    ``trace_inside`` (B, T) per iteration (as :class:`FitResult`'s, row 0 the start);
    ``iterations`` (B,); ``done`` (B,) converged before the cap; ``ok`` (B,) no NaN.
    Static: ``method`` (``paper`` / ``lm``), ``mode`` (``loop`` / ``vmap``), ``batch_size``
    (frames per compiled call: 1 for the loop, the padded batch for ``vmap``) and
    ``n_devices`` (devices the batch ran on). ``results()`` gives one :class:`FitResult`
    per frame."""

    pose: Any
    trace_pose: Any
    trace_cost: Any
    trace_inside: Any
    iterations: Any
    done: Any
    ok: Any
    method: str = eqx.field(static=True, default="")
    mode: str = eqx.field(static=True, default="")
    batch_size: int = eqx.field(static=True, default=1)
    n_devices: int = eqx.field(static=True, default=1)

    def __len__(self) -> int:
        return int(self.pose.shape[0])

    @property
    def inside_rate(self):
        """(B,) final fraction of vertices inside the voxel model."""
        return self.trace_inside[:, -1]

    @property
    def status(self) -> list[str]:
        """Per frame ``"converged"``, ``"max_iter"`` or ``"nan"`` (as the per-frame fitters)."""
        done, ok = np.asarray(self.done), np.asarray(self.ok)
        return [_status(bool(d), bool(o)) for d, o in zip(done, ok)]

    def result(self, i: int) -> FitResult:
        """Frame ``i`` as a :class:`FitResult`."""
        ok = bool(self.ok[i])
        return FitResult(pose=self.pose[i], trace_pose=self.trace_pose[i], trace_cost=self.trace_cost[i],
                         trace_inside=self.trace_inside[i], iterations=self.iterations[i],
                         inside_rate=self.trace_inside[i, -1], ok=ok,
                         status=_status(bool(self.done[i]), ok), method=self.method)

    def results(self) -> list[FitResult]:
        return [self.result(i) for i in range(len(self))]


def _status(done: bool, ok: bool) -> str:
    return "nan" if not ok else ("converged" if done else "max_iter")


def auto_batch_mode(backend: str | None = None) -> str:
    """What ``mode="auto"`` resolves to: ``"loop"`` on the CPU, ``"vmap"`` elsewhere."""
    return "loop" if (backend or jax.default_backend()) == "cpu" else "vmap"


def _method_settings(settings):
    from .api import FitSettings

    if isinstance(settings, FitSettings):
        return settings.method, (settings.paper if settings.method == "paper" else settings.lm)
    if isinstance(settings, PaperSettings):
        return "paper", settings
    if isinstance(settings, LMSettings):
        return "lm", settings
    raise FitError(f"fit_batch: settings must be FitSettings, PaperSettings or LMSettings, got {type(settings).__name__}")


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _batched(items, kind: str, ndim: int, leaf):
    """A sequence of per-frame pytrees or one stacked pytree -> (stacked, n)."""
    if isinstance(items, (list, tuple)):
        if not items:
            raise FitError(f"fit_batch: no {kind}s given")
        try:
            st = _stack(list(items))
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


def _mesh(n_dev: int):
    from jax.sharding import Mesh
    return Mesh(np.array(jax.local_devices()[:n_dev]), ("batch",))


def _shard(tree, n_dev: int):
    from jax.sharding import NamedSharding, PartitionSpec as P
    if n_dev <= 1:
        return tree
    return jax.device_put(tree, NamedSharding(_mesh(n_dev), P("batch")))


_MODELS: dict = {}


def _replicated_model(model, n_dev: int):
    """The model on every device of the mesh (kept per model and device count)."""
    from jax.sharding import NamedSharding, PartitionSpec as P
    if n_dev <= 1:
        return model
    key = (id(model), n_dev)
    if key not in _MODELS:
        _MODELS.clear()
        # The model is kept alive beside its copy, so its id stays its own.
        _MODELS[key] = (model, jax.device_put(model, NamedSharding(_mesh(n_dev), P())))
    return _MODELS[key][1]


@functools.lru_cache(maxsize=64)
def _vmapped_core(method: str, settings):
    from .lm import _lm_core
    from .paper import _paper_core

    def one(model, field, p0, cov):
        _TRACES[method] += 1
        if method == "paper":
            return _paper_core(model, field, p0, settings)
        return _lm_core(model, field, p0, cov, settings)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def _needs_coverage(method: str, settings) -> bool:
    return method == "lm" and settings.objective == "full" and settings.w_cover > 0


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
    F, n = _batched(fields, "field", 3, "sdf")
    p = np.asarray(init_poses)
    if p.shape != (n, N_DOF):
        raise FitError(f"fit_batch: init_poses must have shape ({n}, {N_DOF}) (one start per field), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise FitError(f"fit_batch: init_poses has NaN/inf in frames {sorted({int(i) for i in np.nonzero(~np.isfinite(p))[0]})}")
    P0 = jnp.asarray(p, jnp.float32)
    need_cov = _needs_coverage(method, ms)
    C = None
    if need_cov:
        if coverages is None:
            raise FitError("fit_batch: lm's coverage term needs `coverages` (make_coverage per frame), "
                           "or set w_cover=0 / objective='paper'")
        C, nc = _batched(coverages, "coverage", 3, "points")
        if nc != n:
            raise FitError(f"fit_batch: {nc} coverages for {n} fields")

    if mode == "loop":
        from .lm import fit_lm
        from .paper import fit_paper
        rs = []
        for i in range(n):
            f = fields[i] if isinstance(fields, (list, tuple)) else _take(F, i)
            if method == "paper":
                rs.append(fit_paper(model, f, P0[i], ms))
            else:
                cov = (coverages[i] if isinstance(coverages, (list, tuple)) else _take(C, i)) if need_cov else None
                rs.append(fit_lm(model, f, P0[i], ms, coverage=cov))
        st = lambda a: jnp.stack([getattr(r, a) for r in rs])  # noqa: E731
        return BatchFitResult(st("pose"), st("trace_pose"), st("trace_cost"), st("trace_inside"), st("iterations"),
                              jnp.asarray([r.status == "converged" for r in rs]), jnp.asarray([r.ok for r in rs]),
                              method=method, mode="loop", batch_size=1, n_devices=1)

    n_local = len(jax.local_devices())
    n_dev = min(devices or n_local, n_local)
    if n_dev < 1:
        raise FitError(f"fit_batch: devices must be >= 0, got {devices}")
    B = -(-max(int(pad_to), n) // n_dev) * n_dev
    if C is None:
        from .lm import empty_coverage
        e = empty_coverage()
        C = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), e)
    else:
        C = _pad(C, B)
    args = (_replicated_model(model, n_dev), _shard(_pad(F, B), n_dev), _shard(_pad(P0, B), n_dev), _shard(C, n_dev))
    pose, tp, tc, tr, it, done, ok = _vmapped_core(method, ms)(*args)
    used = len(pose.sharding.device_set)  # what the batch actually ran on
    cut = lambda x: x[:n]  # noqa: E731
    return BatchFitResult(cut(pose), cut(tp), cut(tc), cut(tr), cut(it), cut(done), cut(ok),
                          method=method, mode="vmap", batch_size=B, n_devices=used)
