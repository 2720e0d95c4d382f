import os
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# One persistent compilation cache for the whole run: notebook kernels and CLI
# subprocesses compile the same fitters, and reuse what another process compiled.
_CACHE = Path(__file__).resolve().parent.parent / ".jax_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")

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
