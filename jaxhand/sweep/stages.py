"""The stages of a sweep, simulate -> carve -> field -> fit, on the frames of one chunk,
each timed with compile time kept apart.

:class:`SweepContext` holds a sweep's truth poses and cameras and simulates and degrades
a frame; :func:`carve_frames` carves a chunk's frames and builds their fields (looped or
``carve_batch``); :func:`fit_frames` fits them by :func:`jaxhand.fit.fit_batch` (looped or
vmapped); :class:`CompileTimer` times a stage call with its first compilation apart.
``benchmarks/sweep.py`` times these same functions. Which frames still need which stage,
and the rows they become, are :mod:`jaxhand.sweep.run` and :mod:`jaxhand.sweep.rows`.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..carve import carve, carve_batch
from ..cpu_options import VOXEL_OPTIONS, top_level_jit
from ..errors import JaxhandError
from ..field import build_field
from ..fit import FINGER_DOFS, fit_batch, hand_centre, needs_coverage
from ..hand import default_hand
from ..parallel import workers
from ..sim import Degradation, degrade, named_pose, random_poses, render_silhouettes
from .config import MethodSpec, SweepConfig, view_cameras
from .grid import pose_names

__all__ = ["SweepContext", "CompileTimer", "PROCESS_TIMER", "FrameFields", "CarvedFrames", "FrameFit",
           "hand_centres", "carve_frames", "loop_group", "fit_frames"]

_FINGERS = np.asarray(FINGER_DOFS)


class SweepContext:
    """A sweep's fixed inputs: the hand ``model``, the ``truth`` poses (n_poses, 31)
    (float32, grid order; ``names`` alike) and the carving cameras per (view set,
    degradation), with the frames simulated from them and the start poses."""

    def __init__(self, cfg: SweepConfig, model=None):
        self.cfg = cfg
        self.model = model or default_hand()
        named = [named_pose(n) for n in cfg.poses.named]
        rnd = list(random_poses(cfg.poses.random, seed=cfg.poses.seed, spread=cfg.poses.spread,
                                model=self.model)) if cfg.poses.random else []
        self.truth = np.stack(named + rnd).astype(np.float32)
        self.names = pose_names(cfg)
        self._cams = {}

    def cameras(self, v: int, d: int) -> list:
        """The cameras that carve view set ``v`` under degradation ``d``: the rig with the
        degradation's calibration error (drawn once per degradation)."""
        key = (v, d)
        if key not in self._cams:
            cams = list(view_cameras(self.cfg.views[v]))
            dg = self.cfg.degradations[d]
            if dg.calib_deg > 0 or dg.calib_mm > 0:
                one = np.zeros((1, cams[0].height, cams[0].width), np.uint8)
                _, cams = degrade(one, Degradation(calib_deg=dg.calib_deg, calib_mm=dg.calib_mm, seed=dg.seed), cams)
            self._cams[key] = cams
        return self._cams[key]

    def simulate(self, p: int, v: int, d: int) -> np.ndarray:
        """The true cameras' masks (n_views, H, W) of pose ``p``, degraded (the calibration
        error excluded: it is in :meth:`cameras`)."""
        masks = render_silhouettes(self.model, self.truth[p], list(view_cameras(self.cfg.views[v])))
        dg = self.cfg.degradations[d]
        if dg.noise_px or dg.morph_px or dg.drop_blobs:
            seed = int(np.random.SeedSequence([dg.seed, p]).generate_state(1)[0])
            masks, _ = degrade(masks, Degradation(noise_px=dg.noise_px, morph_px=dg.morph_px,
                                                  drop_blobs=dg.drop_blobs, blob_px=dg.blob_px, seed=seed))
        return masks

    def start_pose(self, p: int, s: int) -> np.ndarray:
        """Start pose ``s`` (:class:`jaxhand.sweep.StartSpec`) of pose ``p``, (31,) float32."""
        st = self.cfg.starts[s]
        x = self.truth[p].copy()
        if st.kind == "flat":
            x[_FINGERS] = 0.0
        elif st.kind == "named":
            x[_FINGERS] = named_pose(st.pose)[_FINGERS]
        if st.perturb_deg > 0:
            rng = np.random.default_rng([st.seed, p])
            x[_FINGERS] += np.radians(rng.uniform(-st.perturb_deg, st.perturb_deg, len(_FINGERS)))
            lo, hi = np.asarray(self.model.lower), np.asarray(self.model.upper)
            x[_FINGERS] = np.clip(x[_FINGERS], lo[_FINGERS], hi[_FINGERS])
        return x.astype(np.float32)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class CompileTimer:
    """Compile time kept out of the stage timings: the first call of each program (a
    hashable key naming it) runs once untimed, and its excess over the timed call that
    follows is reported as compile time (``t_compile_ms``) on the first row that used it.
    ``total_ms``: the compile time counted so far (a caller may reset it)."""

    def __init__(self):
        self.seen = set()
        self.total_ms = 0.0

    def timed(self, key, fn: Callable):
        """``(result, ms, compile_ms)`` of ``fn()``, blocked until ready."""
        if key in self.seen:
            t0 = time.perf_counter()
            r = jax.block_until_ready(fn())
            return r, _ms(t0), 0.0
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first = _ms(t0)
        t0 = time.perf_counter()
        r = jax.block_until_ready(fn())
        dt = _ms(t0)
        comp = max(first - dt, 0.0)
        self.seen.add(key)
        self.total_ms += comp
        return r, dt, comp


#: The programs this process has compiled: JAX keeps compiled programs for the life of the
#: process, so a second sweep in it does not run their first calls twice.
PROCESS_TIMER = CompileTimer()


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


class FrameFields:
    """The fields of a chunk's ``n`` frames: per frame (``items``; None where a stage
    failed) or one batched field (``batched``, from ``carve_batch``, leading axis the
    padded chunk), handed to the fit without unstacking and restacking."""

    def __init__(self, n: int, batched=None):
        self.items = [None] * n
        self.batched = batched

    def ok(self, i: int) -> bool:
        return self.batched is not None or self.items[i] is not None

    def one(self, i: int):
        """The field of frame ``i``."""
        if self.batched is not None:
            return jax.tree.map(lambda x: x[i], self.batched)
        return self.items[i]

    def stacked(self, idx: Sequence[int]):
        """The fields of frames ``idx`` with a leading batch axis."""
        if self.batched is None:
            return _stack([self.items[i] for i in idx])
        if list(idx) == list(range(self.batched.sdf.shape[0])):
            return self.batched
        ix = jnp.asarray(idx)
        return jax.tree.map(lambda x: x[ix], self.batched)


_field_batch = top_level_jit(jax.vmap(lambda vm, c: build_field(vm, center=c)), options=VOXEL_OPTIONS)


def hand_centres(model, poses) -> list:
    """The crop centres (3,) (mm) ``fit_frame`` uses for start poses
    (:func:`jaxhand.fit.hand_centre`: the mean vertex), one per pose."""
    return [hand_centre(model, jnp.asarray(p, jnp.float32)) for p in poses]


class CarvedFrames(NamedTuple):
    """What :func:`carve_frames` gives: the ``fields`` and, per frame, the occupied finest
    voxels, the carve and field ms, the compile ms and the error text ('' if none)."""

    fields: FrameFields
    n_voxels: list
    t_carve_ms: list
    t_field_ms: list
    t_compile_ms: list
    errors: list


def _carve_batched(masks, cameras, level, center, size, timer, views, batch, crop_centers):
    n = len(masks)
    B = max(batch, n)  # padded to the chunk size (copies of the last frame): one program per chunk size
    st = np.stack(list(masks) + [masks[-1]] * (B - n))
    vmb, dt, comp = timer.timed(("carve_batch", views, level, B), lambda: carve_batch(
        st, cameras, level=level, center=center, size=size))
    if crop_centers is None:
        fb, dtf, compf = timer.timed(("field_batch", level, B), lambda: build_field(vmb))
    else:
        C = jnp.stack(list(crop_centers) + [crop_centers[-1]] * (B - n))
        fb, dtf, compf = timer.timed(("field_batch_c", level, B), lambda: _field_batch(vmb, C))
    nvox = [int(vmb.frame(i).n_occupied) for i in range(n)]
    return CarvedFrames(FrameFields(n, fb), nvox, [dt / n] * n, [dtf / n] * n, [comp + compf] + [0.0] * (n - 1),
                        [""] * n)


def carve_frames(masks: Sequence, cameras, level: int, *, center, size: float, timer: CompileTimer, views: str,
                 mode: str = "loop", batch: int = 1, crop_centers=None) -> CarvedFrames:
    """Carve each frame's masks (n_views, H, W) at octree ``level`` in the workspace cube
    (``center``, ``size``, mm) and build its field. ``mode``: ``"loop"`` (one jitted call
    per frame) or ``"batch"`` (one ``carve_batch`` padded to ``batch`` frames; where it
    fails, frame by frame, to find the failing ones); ``views``: the view set's name (its
    programs are timed apart); ``crop_centers``: per frame the world point (mm) its field's
    crop is centred on (as ``fit_frame``: the start pose's hand, :func:`hand_centres`), or
    None for the voxel model's bounding-box centre. Times are per frame (ms); a frame whose
    carve or field failed has no field and its error text."""
    if mode == "batch" and len(masks) > 1:
        try:
            return _carve_batched(masks, cameras, level, center, size, timer, views, batch, crop_centers)
        except JaxhandError:
            pass  # find the failing frame(s) one by one
    n = len(masks)
    out = CarvedFrames(FrameFields(n), [0] * n, [0.0] * n, [0.0] * n, [0.0] * n, [""] * n)
    for i, m in enumerate(masks):
        try:
            vm, out.t_carve_ms[i], comp = timer.timed(("carve", views, level), lambda: carve(
                m, cameras, level=level, center=center, size=size))
            out.t_compile_ms[i] += comp
        except JaxhandError as e:
            out.errors[i] = f"carve: {type(e).__name__}: {e}"
            continue
        try:
            c = None if crop_centers is None else crop_centers[i]
            out.fields.items[i], out.t_field_ms[i], comp = timer.timed(
                ("field", level, c is None), lambda: build_field(vm, center=c))
            out.t_compile_ms[i] += comp
            out.n_voxels[i] = int(vm.n_occupied)
        except JaxhandError as e:
            out.errors[i] = f"field: {type(e).__name__}: {e}"
    return out


class FrameFit(NamedTuple):
    """One frame's fit from :func:`fit_frames`, as NumPy: the final ``pose`` (31,), the
    traces (``trace_pose`` (T, 31), ``trace_cost``, ``trace_inside`` (T,)), the
    ``iterations``, ``ok`` and ``status``, the fit ms (a batched call's time divided by
    its frames), the call's batch size and devices, and the compile ms it cost (on the
    call's first frame)."""

    pose: np.ndarray
    trace_pose: np.ndarray
    trace_cost: np.ndarray
    trace_inside: np.ndarray
    iterations: int
    ok: bool
    status: str
    t_fit_ms: float
    batch_size: int
    n_devices: int
    t_compile_ms: float


def loop_group() -> int:
    """Frames per ``fit_batch`` call of a looped fit (:func:`fit_frames`), and the CPU's
    default chunk (:func:`jaxhand.sweep.choose_execution`): four per thread
    (:func:`jaxhand.parallel.workers`), so that the threads rarely wait for a group's last
    frame."""
    return 4 * workers()


def fit_frames(method: MethodSpec, model, fields: FrameFields, idx: Sequence[int], starts, coverages, *,
               mode: str, batch: int, n_devices: int, timer: CompileTimer, key) -> list[FrameFit]:
    """Fit frames ``idx`` of ``fields`` from ``starts`` (per frame (31,)) by
    :func:`jaxhand.fit.fit_batch` with ``method``'s settings; ``coverages``: per frame the
    coverage data where the method needs it (:func:`jaxhand.fit.needs_coverage`), else
    ignored. ``mode``: ``"loop"`` (one ``fit_batch`` loop call per :func:`loop_group`
    frames, side by side on the CPU's threads, each frame timed as its group's share) or
    ``"vmap"`` (one call for the chunk, padded to ``batch`` frames: one program per chunk
    size, sharded over ``n_devices``). ``key`` names the program for ``timer`` (method, settings, level
    and camera count)."""
    n = len(idx)
    need_cov = needs_coverage(method.method, method.settings)
    if mode == "loop" or n == 0:
        # Groups of loop_group() frames, each one fit_batch call whose frames run side by
        # side on the CPU's threads (jaxhand.parallel); each frame's time is its group's share.
        G = loop_group()
        calls = [([fields.one(i) for i in idx[g:g + G]], np.stack([np.asarray(p) for p in starts[g:g + G]]),
                  list(coverages[g:g + G]) if need_cov else None, len(idx[g:g + G])) for g in range(0, n, G)]
        wkey = ("fit", key)
    else:
        calls = [(fields.stacked(idx), np.stack(starts), list(coverages) if need_cov else None, n)]
        wkey = ("vfit", key, -(-max(batch, n) // n_devices) * n_devices, n_devices)
    out = []
    for F, P0, C, k in calls:
        res, dt, comp = timer.timed(wkey, lambda: fit_batch(model, F, P0, C, method.settings, mode=mode,
                                                            devices=n_devices, pad_to=batch))
        pose, tp, tc, tr, it, ok = (np.asarray(x) for x in (res.pose, res.trace_pose, res.trace_cost,
                                                               res.trace_inside, res.iterations, res.ok))
        for i in range(k):
            out.append(FrameFit(pose[i], tp[i], tc[i], tr[i], int(it[i]), bool(ok[i]), res.status[i], dt / k,
                                res.batch_size, res.n_devices, comp if i == 0 else 0.0))
    return out
