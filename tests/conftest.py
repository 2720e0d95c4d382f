import os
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

import numpy as np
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


#: The slowest test files first: the two workers (pyproject.toml) take whole files in this
#: order, so the long ones do not end up last on one worker while the other waits.
_SLOW_FIRST = ("test_fit.py", "test_reliability.py", "test_shape.py", "test_foreign.py", "test_track.py",
               "test_fit_batch.py", "test_sweep.py", "test_notebooks.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: the rest keep their order
