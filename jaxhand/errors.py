"""The jaxhand exception hierarchy: every user-facing failure is one of these."""


class JaxhandError(Exception):
    """Base of every error jaxhand raises on purpose."""


class CameraError(JaxhandError, ValueError):
    """A camera or calibration is malformed (shape, NaN, not a rotation, ...)."""


class CaptureError(JaxhandError, ValueError):
    """A capture folder is malformed: missing files, frames, sizes, keys."""


class SilhouetteError(JaxhandError, ValueError):
    """A mask is unusable: empty, all hand, cut off by the border, ..."""


class CarveError(JaxhandError, RuntimeError):
    """Carving failed: octree over capacity, hand outside the workspace, ..."""


class FitError(JaxhandError, RuntimeError):
    """A fit could not be run or diverged."""


class ConfigError(JaxhandError, ValueError):
    """A config file or option is malformed."""
