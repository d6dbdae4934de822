"""``python -m drivebet ...``: the ``drivebet`` command (what ``torchrun -m drivebet train ...`` runs)."""

import sys

from drivebet.cli import main

if __name__ == "__main__":   # not when a spawned worker process re-imports the main module
    sys.exit(main())
