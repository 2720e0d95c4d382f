"""The jaxhand exception hierarchy: every user-facing failure is one of these, and every
user-facing warning a :class:`JaxhandWarning`.

An error may carry two hints for the same remedy, one in each of the user's languages:
``hint`` names the Python API argument (``pass allow_empty=True``), ``cli_hint`` the
command-line flag or file (``check the mask of camera 'side'``). ``str(error)`` is the
message with the API hint (what a Python caller reads); the command-line tools print
:meth:`JaxhandError.for_cli` (the message with the command-line hint, or with none where
the remedy has no flag).
"""


class JaxhandError(Exception):
    """Base of every error jaxhand raises on purpose."""

    def __init__(self, message: str = "", *, hint: str | None = None, cli_hint: str | None = None):
        super().__init__(message)
        self.message, self.hint, self.cli_hint = message, hint, cli_hint

    def __str__(self) -> str:
        return self.message + (f"; {self.hint}" if self.hint else "")

    def for_cli(self) -> str:
        """The message as the command line says it: with the command-line hint."""
        return self.message + (f"; {self.cli_hint}" if self.cli_hint else "")


class CameraError(JaxhandError, ValueError):
    """A camera or calibration is malformed (shape, NaN, not a rotation, ...)."""


class CaptureError(JaxhandError, ValueError):
    """A capture folder is malformed: missing files, frames, sizes, keys."""


class SilhouetteError(JaxhandError, ValueError):
    """A mask is unusable: empty, all hand, cut off by the border, ..."""


class CarveError(JaxhandError, RuntimeError):
    """Carving failed: octree over capacity, hand outside the workspace, ..."""


class OctreeOverflowError(CarveError):
    """An octree level holds more GRAY octants than its capacity. ``suggested``: a
    ``capacity=`` for :func:`jaxhand.carve.carve` with twice the room that level needed."""

    def __init__(self, message: str = "", *, suggested: int, hint: str | None = None, cli_hint: str | None = None):
        super().__init__(message, hint=hint, cli_hint=cli_hint)
        self.suggested = int(suggested)


class FitError(JaxhandError, RuntimeError):
    """A fit could not be run or diverged."""


class ConfigError(JaxhandError, ValueError):
    """A config file or option is malformed."""


class JaxhandWarning(UserWarning):
    """Something usable but suspect in the input (a lossy mask file, a view that disagrees
    with the others); the run goes on."""
