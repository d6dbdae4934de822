"""``python -m drivebet ...``: the ``drivebet`` command (what ``torchrun -m drivebet train ...`` runs)."""

import os
import sys

from drivebet.cli import main

if __name__ == "__main__":   # not when a spawned worker process re-imports the main module
    code = main()
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:   # a torchrun rank: skip the teardown (distributed.exit_rank)
        from drivebet.distributed import exit_rank

        exit_rank(code)
    sys.exit(code)
