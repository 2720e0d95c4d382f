"""``python -m jaxhand.carve``: runs :func:`jaxhand.carve.cli.main` (the command lives in
:mod:`jaxhand.carve.cli`, so that importing the package never imports this file and there
is one copy of the command)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
