import os
import sys
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# One persistent compilation cache for every process of the suite: its two pytest workers,
# notebook kernels and CLI subprocesses compile the same fitters and reuse what another one
# compiled. It is jaxhand's own default (jaxhand.compile_cache, thresholds included) moved
# into the repository, so the suite never writes to the user's cache; every process it
# starts inherits the variable. A JAX_COMPILATION_CACHE_DIR or JAXHAND_CACHE set by the
# caller wins.
_CACHE = Path(__file__).resolve().parent.parent / ".jax_cache"
os.environ.setdefault("JAXHAND_CACHE_DIR", str(_CACHE))
# Compiled Python bytecode is written (to the usual __pycache__ folders, which git ignores) by
# every process of the suite, even where the environment says PYTHONDONTWRITEBYTECODE (as this
# machine's does): otherwise each of the suite's ~30 fresh interpreters (command lines, notebook
# kernels, the layout test's imports of each module alone) compiles jaxhand's ~80 source files
# again, ~1 s each time on the 2-core machine. (Not PYTHONPYCACHEPREFIX: Python then ignores the
# installed packages' own bytecode and compiles jax, numpy and scipy again.)
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False

import pytest


@pytest.fixture(scope="session")
def hand():
    from jaxhand.hand import default_hand
    return default_hand()


@pytest.fixture(scope="session")
def cams4():
    from jaxhand.camera import rig
    return rig("4view")


@pytest.fixture(scope="session")
def cams3():
    from jaxhand.camera import rig
    return rig("3view")


#: The test files longest first (their times in a clean-clone run on the 2-core machine, 2026-12-22,
#: a quick hour, 5.0 min in all: shape 102 s, fit 83, track 64, foreign 49, reliability 43, carve 41,
#: field 38, sweep 30, notebooks 26, fit_batch 19, compile_cache 13, calibrate 12, layout 12,
#: program_cache 8; the rest under 7 s each). The two workers (pyproject.toml: loadfile, and no
#: reordering by xdist, which would otherwise order the files by their number of tests) take whole
#: files in this order, so the short ones fill the end and neither worker waits long for the other.
_SLOW_FIRST = ("test_shape.py", "test_fit.py", "test_track.py", "test_foreign.py", "test_reliability.py",
               "test_carve.py", "test_field.py", "test_sweep.py", "test_notebooks.py", "test_fit_batch.py",
               "test_compile_cache.py", "test_calibrate.py", "test_layout.py", "test_program_cache.py",
               "test_hand.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: the rest keep their order
