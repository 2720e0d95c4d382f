"""``python -m jaxhand.calibrate``: runs :func:`jaxhand.calibrate.cli.main` (the command
lives in :mod:`jaxhand.calibrate.cli`, so that importing the package never imports this
file and there is one copy of the command)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
