import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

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
