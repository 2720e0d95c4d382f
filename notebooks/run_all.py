"""Execute the research notebooks in place, so that their figures and tables are stored with
them (GitHub and any notebook viewer show them without running anything).

    python notebooks/run_all.py               # the small defaults (a few minutes on 2 cores)
    python notebooks/run_all.py --full        # FULL = True: the full studies (long)
    python notebooks/run_all.py 02_paper_vs_lm.ipynb

Each notebook runs top to bottom in a fresh kernel from the repository root's ``notebooks``
folder; its outputs replace the stored ones only when every cell succeeded, and the file is
written atomically. ``--full`` sets ``FULL = True`` in the parameters cell for the run and
restores the stored default (``FULL = False``) in the saved file, so the test suite's small
run stays the default.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import nbclient
import nbformat

from jaxhand.files import write_bytes_atomic

HERE = Path(__file__).resolve().parent


def run(path: Path, *, full: bool = False, timeout: int = 3600) -> float:
    """Execute one notebook in place; returns the seconds it took."""
    nb = nbformat.read(path, as_version=4)
    params = next(c for c in nb.cells if c.cell_type == "code")
    stored = params.source
    if full:
        params.source = stored.replace("FULL = False", "FULL = True", 1)
    t0 = time.perf_counter()
    nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    params.source = stored
    write_bytes_atomic(path, nbformat.writes(nb).encode("utf-8"))
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebooks", nargs="*", help="notebook file names (default: all in notebooks/)")
    ap.add_argument("--full", action="store_true", help="run the full studies (FULL = True)")
    args = ap.parse_args(argv)
    paths = [HERE / n for n in args.notebooks] or sorted(HERE.glob("*.ipynb"))
    for p in paths:
        if not p.is_file():
            print(f"error: {p}: no such notebook", file=sys.stderr)
            return 2
        print(f"{p.name}: running ...", flush=True)
        print(f"{p.name}: stored with outputs ({run(p, full=args.full):.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
