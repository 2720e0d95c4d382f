"""Figures: model outlines over the views, and the standard plots of a sweep's results.

Every plot function returns a ``matplotlib.figure.Figure`` made without pyplot (so it
works headless and in notebooks, where a figure as a cell's last value is shown);
:func:`plot_results` writes them all as PNGs (``python -m jaxhand.sweep --plot``).

Sweep plots read a results table (``results.parquet``, see ``jaxhand.sweep.COLUMNS``) as
columns: :func:`load_results` gives ``{column: numpy array or list}``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .files import write_bytes_atomic

__all__ = ["overlay", "save_overlay", "load_results", "select_rows", "plot_error_per_iteration", "plot_inside_per_iteration",
           "plot_level_tradeoff", "plot_error_vs_views", "plot_error_vs_noise", "plot_error_vs_degradation",
           "plot_paper_vs_lm", "plot_basins", "plot_results", "FIGURES"]

_COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"]


def _figure(w=6.4, h=4.0):
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h), layout="constrained")


# --------------------------------------------------------------------------- overlays


def _outline(mask):
    import cv2
    cs, _ = cv2.findContours((np.asarray(mask) > 0).astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    return [c[:, 0, :] for c in cs if len(c) > 2]


def overlay(model, pose, masks, cameras, *, truth=None, title: str | None = None, fig=None):
    """The outline of the hand model at ``pose`` (red) over each view's mask (grey), and
    optionally the outline of ``truth`` (green, dashed). ``masks`` (N, H, W); ``pose``/
    ``truth`` (31,) radians/mm. Returns the figure (one panel per camera)."""
    from .sim import render_silhouettes
    masks = np.asarray(masks)
    n = len(cameras)
    if masks.shape[0] != n:
        from .errors import JaxhandError
        raise JaxhandError(f"overlay: {masks.shape[0]} masks for {n} cameras")
    cols = min(n, 4)
    rows = -(-n // cols)
    fig = fig or _figure(3.2 * cols, 2.6 * rows + (0.3 if title else 0))
    fit = render_silhouettes(model, np.asarray(pose, np.float32), cameras)
    tru = render_silhouettes(model, np.asarray(truth, np.float32), cameras) if truth is not None else None
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for i, ax in enumerate(axes):
        ax.set_axis_off()
        if i >= n:
            continue
        ax.imshow(masks[i] > 0, cmap="Greys", vmin=0, vmax=2.5, interpolation="nearest")
        if tru is not None:
            for c in _outline(tru[i]):
                ax.plot(*np.vstack([c, c[:1]]).T, color="#2ca02c", lw=0.9, ls="--")
        for c in _outline(fit[i]):
            ax.plot(*np.vstack([c, c[:1]]).T, color="#d62728", lw=0.9)
        ax.set_title(cameras[i].name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def save_overlay(path, model, pose, masks, cameras, *, truth=None, title=None, dpi=110) -> Path:
    """:func:`overlay` written as a PNG to ``path`` (atomically)."""
    fig = overlay(model, pose, masks, cameras, truth=truth, title=title)
    return _save(fig, Path(path), dpi)


def _save(fig, path: Path, dpi=110) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return write_bytes_atomic(path, buf.getvalue())


# --------------------------------------------------------------------------- results


def load_results(results) -> dict:
    """Columns of a results table: a path to ``results.parquet`` (or a sweep folder), a
    ``pyarrow.Table``, or an already loaded dict. Scalars become numpy arrays, lists stay
    lists."""
    if isinstance(results, dict):
        return results
    if isinstance(results, (str, Path)):
        import pyarrow.parquet as pq
        p = Path(results)
        if p.is_dir():
            p = p / "results.parquet"
        results = pq.read_table(p)
    out = {}
    for name in results.column_names:
        col = results.column(name)
        vals = col.to_pylist()
        import pyarrow as pa
        if pa.types.is_list(col.type):
            out[name] = vals
        else:
            out[name] = np.asarray(vals)
    return out


def select_rows(r: dict, mask) -> dict:
    """The rows of a loaded results table (:func:`load_results`) where ``mask`` (rows,) is
    true, as a table of the same columns."""
    idx = np.nonzero(mask)[0]
    return {k: (v[idx] if isinstance(v, np.ndarray) else [v[i] for i in idx]) for k, v in r.items()}


def _traces(r: dict, col: str) -> np.ndarray:
    """Rows of a list column as a (rows, T) float array (NaN-padded)."""
    tr = [np.asarray(x if x is not None else [], np.float64) for x in r[col]]
    T = max((len(x) for x in tr), default=0)
    a = np.full((len(tr), T), np.nan)
    for i, x in enumerate(tr):
        a[i, :len(x)] = x
        if len(x) and len(x) < T:
            a[i, len(x):] = x[-1]  # a finished trace repeats its final state
    return a


def _methods(r):
    return list(dict.fromkeys(r["method"].tolist()))


def _ok(r):
    return r["status"] != "error"


def _per_method_traces(r, col, ylabel, title, ylim=None):
    methods = _methods(r)
    levels = sorted(set(r["level"].tolist()))
    fig = _figure(4.2 * len(methods), 3.6)
    axes = fig.subplots(1, len(methods), squeeze=False, sharey=True)[0]
    for ax, m in zip(axes, methods):
        for j, lv in enumerate(levels):
            s = select_rows(r, (r["method"] == m) & (r["level"] == lv) & _ok(r))
            if not len(s["level"]):
                continue
            a = _traces(s, col)
            mean = np.nanmean(a, 0)
            x = np.arange(a.shape[1])
            edge = float(s["voxel_mm"][0])
            ax.plot(x, mean, color=_COLORS[j % len(_COLORS)], label=f"L{lv} ({edge:g} mm)")
            if a.shape[0] > 1:
                lo, hi = np.nanpercentile(a, [10, 90], axis=0)
                ax.fill_between(x, lo, hi, color=_COLORS[j % len(_COLORS)], alpha=0.06, lw=0)
        ax.set_title(f"{m}", fontsize=10)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        if ylim:
            ax.set_ylim(*ylim)
    axes[0].set_ylabel(ylabel)
    axes[-1].legend(fontsize=8, title="octant size", title_fontsize=8)
    fig.suptitle(title, fontsize=11)
    return fig


def plot_error_per_iteration(results):
    """The paper's Fig. 13: mean finger-joint error per iteration, a line per octree level
    (mean over the cases; band: 10th-90th percentile), a panel per method."""
    r = load_results(results)
    return _per_method_traces(r, "trace_err_mean_deg", "mean joint error (deg)",
                              "Joint angle error per iteration (cf. Ueda et al. Fig. 13)")


def plot_inside_per_iteration(results):
    """The paper's Fig. 14: fraction of model vertices inside the voxel model per
    iteration, a line per level, a panel per method."""
    r = load_results(results)
    return _per_method_traces(r, "trace_inside", "vertices inside the voxel model",
                              "Inside rate per iteration (cf. Ueda et al. Fig. 14)", ylim=None)


def _agg(vals):
    v = np.asarray(vals, np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return np.nan, np.nan, np.nan
    return float(v.mean()), float(np.percentile(v, 5)), float(np.percentile(v, 95))


def _band(ax, r, method, key, values, color):
    """Method ``method``'s final mean joint error against ``r[key]`` at ``values``: the mean
    as a line, the 5-95 % range as a band. Returns the colour."""
    st = [_agg(r["err_mean_deg"][(r["method"] == method) & (r[key] == v)]) for v in values]
    mean, lo, hi = (np.array(x) for x in zip(*st))
    ax.plot(values, mean, "o-", color=color, label=method)
    ax.fill_between(values, lo, hi, color=color, alpha=0.12, lw=0)
    return color


def plot_level_tradeoff(results):
    """Accuracy against speed over octree levels (the paper's §6.3): final mean joint
    error (5-95 % band) and ms per fitted frame (total, and the fit alone) per level."""
    r = load_results(results)
    methods = _methods(r)
    levels = sorted(set(r["level"].tolist()))
    fig = _figure(9.0, 3.6)
    a1, a2 = fig.subplots(1, 2)
    for j, m in enumerate(methods):
        c = _band(a1, r, m, "level", levels, _COLORS[j % len(_COLORS)])
        tt = [np.nanmean(r["t_total_ms"][(r["method"] == m) & (r["level"] == lv)]) for lv in levels]
        tf = [np.nanmean(r["t_fit_ms"][(r["method"] == m) & (r["level"] == lv)]) for lv in levels]
        a2.plot(levels, tt, "o-", color=c, label=f"{m}: total")
        a2.plot(levels, tf, "s--", color=c, alpha=0.7, label=f"{m}: fit")
    edge = {lv: float(r["voxel_mm"][r["level"] == lv][0]) for lv in levels}
    for ax in (a1, a2):
        ax.set_xticks(levels, [f"L{lv}\n{edge[lv]:g} mm" for lv in levels])
        ax.grid(alpha=0.3)
    a1.set_ylabel("final mean joint error (deg)")
    a1.legend(fontsize=8)
    a2.set_ylabel("ms per fitted frame")
    a2.set_yscale("log")
    a2.legend(fontsize=7)
    fig.suptitle("Accuracy and time against octree level", fontsize=11)
    return fig


def _per_value_axis(results, key):
    """``(table, methods, the sorted values of column key, figure, its one axis)``."""
    r = load_results(results)
    fig = _figure(6.4, 3.6)
    return r, _methods(r), sorted(set(r[key].tolist())), fig, fig.subplots()


def _finish(fig, ax, xlabel, ylabel, title, grid_axis="both"):
    """Label, grid, legend and title one axis of a single-axis figure; returns the figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, axis=grid_axis)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=11)
    return fig


def _bar_by(r, key, labels, xlabel, title):
    methods = _methods(r)
    fig = _figure(6.4, 3.6)
    ax = fig.subplots()
    w = 0.8 / max(len(methods), 1)
    x = np.arange(len(labels))
    for j, m in enumerate(methods):
        st = [_agg(r["err_mean_deg"][(r["method"] == m) & (r[key] == lab)]) for lab in labels]
        mean, lo, hi = (np.array(v) for v in zip(*st))
        ax.bar(x + (j - (len(methods) - 1) / 2) * w, mean, w, color=_COLORS[j % len(_COLORS)], label=m,
               yerr=np.vstack([mean - lo, hi - mean]), capsize=2, error_kw={"lw": 0.8})
    ax.set_xticks(x, [str(lab) for lab in labels])
    return _finish(fig, ax, xlabel, "final mean joint error (deg)", title, grid_axis="y")


def plot_error_vs_views(results):
    """Final error per view set (bars: mean; whiskers: 5-95 %), per method."""
    r = load_results(results)
    order = sorted(set(r["views"].tolist()), key=lambda v: (int(r["n_views"][r["views"] == v][0]), v))
    return _bar_by(r, "views", order, "view set", "Error against the number of views")


def plot_error_vs_noise(results):
    """Final error against the silhouette outline noise (px), per method."""
    r, methods, noise, fig, ax = _per_value_axis(results, "noise_px")
    for j, m in enumerate(methods):
        _band(ax, r, m, "noise_px", noise, _COLORS[j % len(_COLORS)])
    return _finish(fig, ax, "silhouette outline noise (px)", "final mean joint error (deg)",
                   "Error against silhouette noise")


def plot_error_vs_degradation(results):
    """Final error per named degradation, per method."""
    r = load_results(results)
    return _bar_by(r, "degradation", list(dict.fromkeys(r["degradation"].tolist())), "degradation",
                   "Error per silhouette degradation")


def plot_paper_vs_lm(results, *, level: int | None = None):
    """Convergence of the methods side by side at one level (default: the one nearest 7):
    mean joint error per iteration and per millisecond of fitting."""
    r = load_results(results)
    levels = sorted(set(r["level"].tolist()))
    level = level if level is not None else min(levels, key=lambda lv: abs(lv - 7))
    r = select_rows(r, (r["level"] == level) & _ok(r))
    fig = _figure(9.0, 3.6)
    a1, a2 = fig.subplots(1, 2, sharey=True)
    for j, m in enumerate(_methods(r)):
        c = _COLORS[j % len(_COLORS)]
        s = select_rows(r, r["method"] == m)
        a = _traces(s, "trace_err_mean_deg")
        mean = np.nanmean(a, 0)
        x = np.arange(a.shape[1])
        a1.plot(x, mean, color=c, label=m)
        ms_per_it = float(np.nanmean(s["t_fit_ms"])) / max(a.shape[1] - 1, 1)
        a2.plot(x * ms_per_it, mean, color=c, label=f"{m} ({ms_per_it:.2g} ms/it)")
    a1.set_xlabel("iteration")
    a2.set_xlabel("fit time (ms)")
    a1.set_ylabel("mean joint error (deg)")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"paper vs lm convergence (level {level})", fontsize=11)
    return fig


def plot_basins(results, *, success_deg: float = 5.0):
    """Basins of convergence: the fraction of fits whose final mean joint error is below
    ``success_deg`` against the start perturbation (deg), per method."""
    r, methods, pert, fig, ax = _per_value_axis(results, "start_perturb_deg")
    for j, m in enumerate(methods):
        rate = []
        for p in pert:
            e = r["err_mean_deg"][(r["method"] == m) & (r["start_perturb_deg"] == p)]
            rate.append(float(np.mean(np.nan_to_num(e, nan=np.inf) < success_deg)) if e.size else np.nan)
        ax.plot(pert, rate, "o-", color=_COLORS[j % len(_COLORS)], label=m)
    ax.set_ylim(-0.05, 1.05)
    return _finish(fig, ax, "start perturbation per finger DOF (deg, uniform half-range)",
                   f"success rate (error < {success_deg:g} deg)", "Basins of convergence")


#: The standard figures: file stem -> (function, the grid coordinate that must vary or None).
FIGURES = {
    "fig13_error_per_iteration": (plot_error_per_iteration, None),
    "fig14_inside_per_iteration": (plot_inside_per_iteration, None),
    "level_tradeoff": (plot_level_tradeoff, None),
    "paper_vs_lm": (plot_paper_vs_lm, None),
    "error_vs_views": (plot_error_vs_views, "views"),
    "error_vs_noise": (plot_error_vs_noise, "noise_px"),
    "error_vs_degradation": (plot_error_vs_degradation, "degradation"),
    "basins": (plot_basins, "start_perturb_deg"),
}


def plot_results(results, out_dir, *, dpi: int = 110, always: bool = False) -> list[Path]:
    """Write the standard figures of a results table into ``out_dir`` as PNGs; returns
    their paths. A figure whose grid coordinate does not vary in the results (e.g. error
    against views for one view set) is skipped unless ``always``."""
    r = load_results(results)
    if not len(r.get("row_id", [])):
        from .errors import JaxhandError
        raise JaxhandError(f"plot_results: {results} holds no rows")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for stem, (fn, vary) in FIGURES.items():
        if vary is not None and not always and len(set(np.asarray(r[vary]).tolist())) < 2:
            continue
        paths.append(_save(fn(r), out_dir / f"{stem}.png", dpi))
    return paths
