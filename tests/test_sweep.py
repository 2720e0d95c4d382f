"""Sweeps: the grid, the results file, resume after an interruption, refusal of a changed
config, sharding over 2 CPU devices and a 2-process run.

Kept small (2 poses x 2 levels x 2 methods): compile time dominates. The grid uses the
fit tests' rig, levels and default settings (4 views; levels 7 and 8 share one field size,
so one compiled fit per method), one sweep is shared by the module, and the subprocesses
inherit the suite's persistent compilation cache (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from jaxhand import sweep as sw  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

# The acceptance grid (default method settings).
SMALL = {
    "name": "test-small",
    "views": ["4view"],
    "levels": [7, 8],
    "methods": ["paper", "lm-paper"],
    "poses": {"named": ["paper-mp10", "point"]},
    "run": {"progress": False},
}
TIME_COLS = {"t_sim_ms", "t_carve_ms", "t_field_ms", "t_fit_ms", "t_total_ms", "t_compile_ms"}


def _env(**extra) -> dict:
    env = dict(os.environ)  # the suite's JAX_COMPILATION_CACHE_DIR included
    env.update({"PYTHONPATH": str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""), "JAX_PLATFORMS": "cpu"})
    env.update(extra)
    return env


def _cfg(**over):
    doc = json.loads(json.dumps(SMALL))
    for k, v in over.items():
        doc[k] = v
    return sw.sweep_config_from_dict(doc)


@pytest.fixture(scope="module")
def small(tmp_path_factory, background):
    # `background` first: its subprocesses run while this process sweeps.
    out = tmp_path_factory.mktemp("sweep") / "small"
    cfg = _cfg()
    table = sw.run_sweep(cfg, out, quiet=True)
    return cfg, out, table


def _rows(table):
    return {r["row_id"]: r for r in table.to_pylist()}


def _same(a: dict, b: dict, *, skip=TIME_COLS, atol=0.0, rtol: dict | None = None):
    """Row ``a`` equals row ``b`` column by column: exactly, or within ``atol`` (degrees, mm,
    rates); ``rtol`` maps a column to a relative tolerance used instead."""
    rtol = rtol or {}
    for k in a:
        if k in skip:
            continue
        x, y = a[k], b[k]
        if isinstance(x, (list, float)) and x is not None and y is not None:
            r = rtol.get(k, 0.0)
            np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), atol=0.0 if r else atol,
                                       rtol=r, err_msg=f"{a['row_id']} {k}", equal_nan=True)
        else:
            assert x == y, (a["row_id"], k, x, y)


def test_small_sweep_columns_and_grid(small):
    cfg, out, table = small
    assert table is not None and table.num_rows == 2 * 2 * 2 == cfg.n_rows
    assert table.column_names == list(sw.COLUMNS)
    assert (out / "results.parquet").exists() and (out / "summary.md").exists()
    disk = pq.read_table(out / "results.parquet")
    assert disk.column_names == list(sw.COLUMNS)
    meta = disk.schema.metadata
    assert json.loads(meta[b"jaxhand.dof_names"])[0] == "wrist_tx"
    assert json.loads(meta[b"jaxhand.sweep_config"])["hash"] == sw.config_hash(cfg)
    rows = disk.to_pylist()
    ids = [r["row_id"] for r in rows]
    assert len(set(ids)) == len(ids)
    assert [r["row_index"] for r in rows] == list(range(len(rows)))  # grid order
    assert {(r["pose"], r["level"], r["method"]) for r in rows} == {
        (p, lv, m) for p in ("paper-mp10", "point") for lv in (7, 8) for m in ("paper", "lm-paper")}
    for r in rows:
        T = 41 if r["method"] == "paper" else 31  # the default caps + the start
        assert r["status"] in ("converged", "max_iter") and r["ok"] and r["error"] == ""
        assert len(r["fit_pose"]) == 31 and len(r["err_dof_deg"]) == 25
        for c in ("trace_err_mean_deg", "trace_err_max_deg", "trace_tip_mm", "trace_inside", "trace_cost"):
            assert len(r[c]) == T, c
        assert np.asarray(r["trace_err_dof_deg"]).shape == (T, 25)
        assert r["voxel_mm"] == 512 / 2 ** r["level"] and r["n_views"] == 4
        assert r["solver"] == ("paper" if r["method"] == "paper" else "lm")
        assert r["trace_err_mean_deg"][-1] == pytest.approx(r["err_mean_deg"], abs=1e-4)
        assert 0 <= r["inside_rate"] <= 1 and r["t_fit_ms"] > 0
        assert r["t_total_ms"] == pytest.approx(r["t_sim_ms"] + r["t_carve_ms"] + r["t_field_ms"] + r["t_fit_ms"],
                                                rel=1e-4)
    summ = sw.summary_table(disk)
    assert [(s["level"], s["method"]) for s in summ] == [(7, "paper"), (7, "lm-paper"), (8, "paper"), (8, "lm-paper")]
    assert all(s["rows"] == 2 for s in summ)


def test_sweep_equals_fitting_one_at_a_time(small):
    from jaxhand.camera import rig
    from jaxhand.fit import FitSettings, fit_frame, pose_errors
    from jaxhand.hand import default_hand
    from jaxhand.sim import named_pose, render_silhouettes

    cfg, _, table = small
    model = default_hand()
    cams = rig("4view")
    poses, truths = [], []
    for r in table.to_pylist():
        truth = named_pose(r["pose"])
        masks = render_silhouettes(model, truth, cams)
        start = truth.copy()
        start[6:] = 0.0  # the "flat" start
        ms = next(m for m in cfg.methods if m.name == r["method"])
        res, _ = fit_frame(masks, cams, start, FitSettings(method=ms.method, level=r["level"], paper=ms.paper,
                                                           lm=ms.lm), model=model)
        pose = np.asarray(res.pose, np.float64)
        want = pose.copy()
        want[3:] = np.degrees(want[3:])
        np.testing.assert_allclose(r["fit_pose"], want, atol=1e-4, err_msg=r["row_id"])
        assert r["iterations"] == int(res.iterations) and r["status"] == res.status
        np.testing.assert_allclose(r["trace_inside"], np.asarray(res.trace_inside), atol=1e-6)
        poses.append(pose)
        truths.append(truth)
    e = pose_errors(np.stack(poses), np.stack(truths), model)  # all rows in one call
    rows = table.to_pylist()
    np.testing.assert_allclose([r["err_mean_deg"] for r in rows], e["mean_deg"], atol=1e-4)
    np.testing.assert_allclose([r["err_max_deg"] for r in rows], e["max_deg"], atol=1e-4)
    np.testing.assert_allclose([r["tip_mm"] for r in rows], e["tip_mm"], atol=1e-3)
    np.testing.assert_allclose([r["err_dof_deg"] for r in rows], e["per_dof_deg"], atol=1e-4)


class _Stop(KeyboardInterrupt):
    pass


def test_interrupt_and_resume_gives_the_same_file(small, tmp_path):
    _, _, ref = small
    cfg = _cfg(run={"progress": False, "batch": 1})  # rows logged one frame at a time
    out = tmp_path / "resume"

    def stop_after(k):
        def cb(n):
            if n >= k:
                raise _Stop()
        return cb

    with pytest.raises(_Stop):
        sw.run_sweep(cfg, out, quiet=True, on_rows=stop_after(3))
    assert not (out / "results.parquet").exists()
    first = _rows(sw.read_rows(out))
    assert len(first) == 3
    # A kill in the middle of a write leaves a torn last batch: it is dropped and redone.
    (log,) = (out / "rows").glob("*.arrows")
    log.write_bytes(log.read_bytes()[:-40])
    kept = _rows(sw.read_rows(out, warn=False))
    assert len(kept) == 2 and set(kept) <= set(first)

    computed = []
    table = sw.run_sweep(cfg, out, quiet=True, on_rows=computed.append)
    assert computed[-1] == cfg.n_rows - 2  # nothing finished was recomputed
    assert table.num_rows == cfg.n_rows
    disk = pq.read_table(out / "results.parquet")
    ids = disk.column("row_id").to_pylist()
    assert len(set(ids)) == len(ids) == cfg.n_rows
    assert disk.column_names == ref.column_names
    got, want = _rows(disk), _rows(ref)
    assert list(got) == list(want)  # same rows in the same order
    for rid in want:
        _same(got[rid], want[rid])
    for rid in kept:  # rows from before the interruption are kept as they were, times included
        _same(got[rid], kept[rid], skip=())
    # Running it again computes nothing.
    again = []
    sw.run_sweep(cfg, out, quiet=True, on_rows=again.append)
    assert again == []


def test_changed_config_is_refused(small, tmp_path, capsys):
    cfg, out, _ = small
    changed = _cfg(levels=[6, 8])
    with pytest.raises(sw.SweepRefused) as e:
        sw.run_sweep(changed, out, quiet=True)
    msg = str(e.value)
    assert "different sweep config" in msg and "levels" in msg and "--restart" in msg
    # The CLI says so and exits 2, touching nothing.
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(_toml(SMALL))
    before = sorted(p.name for p in (out / "rows").iterdir())
    rc = sw.main(["--config", str(cfg_file), "--out", str(out), "--set", "paper.max_iter=41"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "refusing to resume" in err and "paper.max_iter: 40 -> 41" in err
    assert sorted(p.name for p in (out / "rows").iterdir()) == before
    # Execution options are not part of the identity: resuming with another batch is fine.
    assert sw.config_hash(dataclasses.replace(cfg, run=sw.RunOptions(batch=8))) == sw.config_hash(cfg)


def _toml(doc: dict) -> str:
    lines, tables = [], []
    for k, v in doc.items():
        (tables if isinstance(v, dict) else lines).append((k, v))
    out = [f"{k} = {json.dumps(v)}" for k, v in lines]
    for k, v in tables:
        out.append(f"[{k}]")
        out += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
    return "\n".join(out) + "\n"


def test_config_file_flags_and_errors(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(_toml(SMALL))
    cfg = sw.load_sweep_config(f)
    assert cfg == _cfg()
    args = sw.parse_args(["--levels", "5,6,7", "--methods", "paper,lm-full", "--random", "3", "--batch", "8"])
    cfg2 = sw.load_sweep_config(f, sw.flag_overrides(args))
    assert cfg2.levels == (5, 6, 7) and [m.name for m in cfg2.methods] == ["paper", "lm-full"]
    assert cfg2.methods[1].lm.objective == "full" and cfg2.methods[1].lm.max_steps == 30
    assert cfg2.n_poses == 5 and cfg2.run.batch == 8
    # The shipped configs parse.
    for p in sorted((ROOT / "configs").glob("sweep_*.toml")):
        sw.load_sweep_config(p)
    with pytest.raises(sw.ConfigError, match="did you mean 'levels'"):
        sw.sweep_config_from_dict({"levls": [5]})
    with pytest.raises(sw.ConfigError, match="unknown pose"):
        sw.sweep_config_from_dict({"poses": {"named": ["nope"]}})
    with pytest.raises(sw.ConfigError, match="max_iter"):
        sw.sweep_config_from_dict({"paper": {"max_itr": 3}})


def test_plots_and_overlay(small, tmp_path):
    from jaxhand import viz
    from jaxhand.camera import rig
    from jaxhand.hand import default_hand
    from jaxhand.sim import named_pose, render_silhouettes

    _, out, _ = small
    rc = sw.main(["--plot", str(out / "results.parquet"), "--out", str(tmp_path / "fig")])
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert names == sorted(f"{s}.png" for s in ("fig13_error_per_iteration", "fig14_inside_per_iteration",
                                                 "level_tradeoff", "paper_vs_lm"))
    model, cams = default_hand(), rig("4view")
    truth = named_pose("point")
    p = viz.save_overlay(tmp_path / "ov.png", model, named_pose("flat"), render_silhouettes(model, truth, cams),
                         cams, truth=truth)
    assert p.stat().st_size > 1000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Proc:
    def __init__(self, args, env, cwd=ROOT):
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
        self.rc = self.err = None

    def wait(self, timeout=300):
        if self.rc is None:
            try:
                _, self.err = self.p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                _, self.err = self.p.communicate()
            self.rc = self.p.returncode
        return self.rc, self.err


# The subprocess run: 4 poses x level 8 x paper, 2 processes (jax.distributed) with 2
# forced host devices each; each process fits its chunk of 2 poses as one vmapped batch
# sharded over its 2 devices. One run checks sharding and multi-process at once (every
# extra process costs a cold compile: a CPU process other than process 0 cannot read the
# persistent cache, whose keys include the device assignment).
DIST = dict(SMALL, levels=[8], methods=["paper"], poses={"named": ["paper-mp10", "point", "fist", "spread"]},
            run={"progress": False, "fit": "vmap", "batch": 2, "devices": 2})


@pytest.fixture(scope="module")
def background(tmp_path_factory):
    """Starts the subprocess run (see DIST) so that it overlaps this process's work."""
    tmp = tmp_path_factory.mktemp("bg")
    cfg_file = tmp / "d.toml"
    cfg_file.write_text(_toml(DIST))
    port = _free_port()
    out = tmp / "dist"
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    procs = [_Proc([sys.executable, "-m", "jaxhand.sweep", "--config", str(cfg_file), "--out", str(out),
                    "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)], env)
             for i in range(2)]
    yield out, procs
    for pr in procs:
        if pr.p.poll() is None:
            pr.p.kill()
            pr.p.wait()


def _background_table(background):
    out, procs = background
    for i, pr in enumerate(procs):
        rc, err = pr.wait()
        assert rc == 0, f"process {i}:\n{err[-3000:]}"
    return out, pq.read_table(out / "results.parquet")


@pytest.fixture(scope="module")
def dist_reference(small, tmp_path_factory):
    """The DIST grid on one device, frame by frame (loop): what the subprocess run must
    reproduce."""
    cfg = sw.sweep_config_from_dict(dict(DIST, run={"progress": False, "fit": "loop"}))
    return _rows(sw.run_sweep(cfg, tmp_path_factory.mktemp("ref") / "ref", quiet=True))


def test_two_device_sharded_equals_single_device(background, dist_reference):
    """Each process's vmapped fit, sharded over its 2 (forced host) devices, reproduces
    the single-device frame-by-frame rows."""
    _, table = _background_table(background)
    got = _rows(table)
    assert set(got) == set(dist_reference)
    # The cost is a float32 sum over ~2000 vertices of order 1e5, where one ulp is ~0.01:
    # a batch of 2 over 2 devices may add in another order than a batch of 1 (XLA does not
    # promise the same reduction order across programs), so it is held to ~8 ulps (rtol
    # 1e-6) rather than to an absolute 1e-4 below its float32 resolution;
    # tests/test_fit_batch.py holds the same comparison to rtol 1e-3.
    for rid, g in got.items():
        assert g["n_devices"] == 2 and g["batch_size"] == 2  # n_devices: read off the result's sharding
        _same(g, dist_reference[rid], skip=TIME_COLS | {"batch_size", "n_devices", "process"}, atol=1e-4,
              rtol={"trace_cost": 1e-6})


def test_two_processes_write_parts_and_merge(background, dist_reference):
    """``jax.distributed`` with 2 local CPU processes: each takes its share of the grid and
    writes its own part, the last to finish merges; ``--merge`` redoes it."""
    out, table = _background_table(background)
    parts = sorted(p.name for p in (out / "rows").glob("*.arrows"))
    assert [n[:4] for n in parts] == ["p000", "p001"]
    procs = table.column("process").to_pylist()
    assert sorted(procs) == [0, 0, 1, 1]
    assert table.column("row_id").to_pylist() == list(dist_reference)  # merged in grid order
    (out / "results.parquet").unlink()
    assert sw.main(["--merge", str(out)]) == 0
    assert pq.read_table(out / "results.parquet").num_rows == 4


def test_auto_execution_loops_in_chunks_of_four_frames_a_thread():
    """On a CPU ``auto`` loops in chunks whose frames are fitted side by side
    (``jaxhand.parallel``), four a thread; on an accelerator it batches 64."""
    from jaxhand.parallel import threads
    from jaxhand.sweep.stages import loop_group

    for n in (1, 2, 3):
        with threads(n):
            assert loop_group() == 4 * n
            assert sw.choose_execution(sw.RunOptions(), backend="cpu") == (4 * n, "loop", "loop", 1)
    gpu = sw.choose_execution(sw.RunOptions(), backend="gpu")
    assert gpu.batch == 64 and gpu.carve == "batch" and gpu.fit == "vmap"
    assert sw.choose_execution(sw.RunOptions(batch=3), backend="cpu").batch == 3
