"""The research notebooks run top to bottom from a fresh kernel at their small defaults
(any cell error fails), and are stored with their outputs (figures and tables visible
without running them; ``python notebooks/run_all.py`` regenerates them).

Their small defaults use the fit tests' levels (7-8) and default method settings, so the
fitters come from the suite's persistent compilation cache (tests/conftest.py).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def test_notebooks_present_and_stored_with_outputs():
    names = [p.stem for p in NOTEBOOKS]
    for want in ("01_paper_reproduction", "02_paper_vs_lm", "03_octree_levels"):
        assert want in names
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        # Every code cell ran, in order, without an error, and the figures are stored.
        counts = [c.get("execution_count") for c in code]
        assert all(isinstance(n, int) for n in counts) and counts == sorted(counts), f"{p.name}: not run in order"
        outputs = [o for c in code for o in c.get("outputs", [])]
        assert not [o for o in outputs if o.get("output_type") == "error"], f"{p.name} stores an error"
        assert any("image/png" in o.get("data", {}) for o in outputs), f"{p.name} stores no figure"
        # The first code cell holds the parameters (small defaults, FULL for a full study).
        assert "parameters" in code[0].metadata.get("tags", []) and "FULL = False" in code[0].source, p.name


def _execute(path: Path, workdir: Path):
    """Run a notebook in a fresh kernel; ``None`` or the error text."""
    nb = nbformat.read(path, as_version=4)
    for c in nb.cells:  # run from scratch, not on top of the stored outputs
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3",
                                     resources={"metadata": {"path": str(workdir)}})
    try:
        client.execute()
    except Exception as e:  # CellExecutionError names the cell and shows its traceback
        return f"{path.name}: {type(e).__name__}: {e}"
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    return f"{path.name}: error outputs {errors}" if errors else None


def test_notebooks_execute(tmp_path, monkeypatch):
    """Every notebook, each in a fresh kernel (which inherits the suite's persistent
    compilation cache, tests/conftest.py). The first runs alone and fills the cache with
    what the fit tests have not; the others then run side by side."""
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("PYTHONPATH", str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    dirs = {p: tmp_path / p.stem for p in NOTEBOOKS}
    for d in dirs.values():
        d.mkdir()
    first, rest = NOTEBOOKS[0], NOTEBOOKS[1:]
    errors = [_execute(first, dirs[first])]
    with ThreadPoolExecutor(2) as ex:
        errors += list(ex.map(lambda p: _execute(p, dirs[p]), rest))
    errors = [e for e in errors if e]
    assert not errors, "\n\n".join(errors)
