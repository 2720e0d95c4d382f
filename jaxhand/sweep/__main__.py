"""``python -m jaxhand.sweep``: runs the sweep command line, :func:`jaxhand.sweep.cli.main`
(the flags are documented there and by ``--help``). It holds nothing else."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
