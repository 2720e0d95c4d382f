"""A results table in brief: per (level, method) the rows, ok rate, joint errors,
fingertip error, inside rate and time per frame, as a list of dicts, a Markdown table and
CSV.

It reads any table with the sweep's columns (:data:`jaxhand.sweep.COLUMNS`) and writes
nothing itself; the figures are :func:`jaxhand.viz.plot_results`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["summary_table", "format_summary", "summary_csv"]

_COLS = ("level", "method", "err_mean_deg", "err_max_deg", "tip_mm", "inside_rate", "t_total_ms", "t_fit_ms", "ok")


def _stat(f, x) -> float:
    return float(f(x)) if x.size else float("nan")


def _group_summary(lv, m, g) -> dict:
    finite = lambda c: g(c)[np.isfinite(g(c))]  # noqa: E731
    e = finite("err_mean_deg")
    return {
        "level": lv, "method": m, "rows": len(g("ok")), "ok_pct": round(100.0 * float(np.mean(g("ok"))), 1),
        "err_mean_deg": round(_stat(np.mean, e), 3),
        "err_p95_deg": round(_stat(lambda x: np.percentile(x, 95), e), 3),
        "err_max_deg": round(_stat(np.max, e), 3),
        "worst_joint_deg": round(_stat(np.max, finite("err_max_deg")), 2),
        "tip_mm": round(_stat(np.mean, finite("tip_mm")), 2),
        "inside": round(_stat(np.mean, finite("inside_rate")), 4),
        "ms_per_frame": round(_stat(np.mean, g("t_total_ms")), 1),
        "fit_ms": round(_stat(np.mean, g("t_fit_ms")), 1),
    }


def summary_table(table) -> list[dict]:
    """Per (level, method) of a results table: rows, ok %, mean / 95th percentile / max of
    the mean joint error (deg), worst joint (deg), fingertip mm, inside rate, ms per fitted
    frame (total and fit); levels ascending, methods in their order of appearance."""
    cols = {c: table.column(c).to_pylist() for c in _COLS}
    groups: dict = {}
    for i in range(table.num_rows):
        groups.setdefault((cols["level"][i], cols["method"][i]), []).append(i)
    method_order = list(dict.fromkeys(cols["method"]))
    out = []
    for lv, m in sorted(groups, key=lambda k: (k[0], method_order.index(k[1]))):
        ix = groups[(lv, m)]
        out.append(_group_summary(lv, m, lambda c: np.asarray([cols[c][i] for i in ix], np.float64)))
    return out


def format_summary(rows: list[dict]) -> str:
    """The summary rows as a Markdown table."""
    if not rows:
        return "(no rows)"
    hdr = list(rows[0])
    cells = [[str(r[h]) for h in hdr] for r in rows]
    w = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(hdr)]
    line = lambda xs: "| " + " | ".join(x.rjust(w[i]) for i, x in enumerate(xs)) + " |"  # noqa: E731
    return "\n".join([line(hdr), "|" + "|".join("-" * (x + 2) for x in w) + "|"] + [line(c) for c in cells])


def summary_csv(rows: list[dict]) -> str:
    """The summary rows as CSV (a header line, then one line per row)."""
    hdr = list(rows[0]) if rows else []
    return ",".join(hdr) + "\n" + "".join(",".join(str(r[h]) for h in hdr) + "\n" for r in rows)
