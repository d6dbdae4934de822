"""Module-level tasks for the ``drivebet.parallel`` tests (light imports: worker processes load this)."""

import os
import time
from pathlib import Path

from drivebet.errors import DataError


def square_late(i: int) -> int:
    """i * i, the first tasks finishing last (results arrive out of order)."""
    time.sleep(0.05 * (4 - i))
    return i * i


def attempt_and_fail(marker: str, i: int) -> int:
    """Appends ``i`` to file ``marker`` per attempt; task 1 always raises, task 2 is a bad input; else i + 100."""
    with open(marker, "a") as f:
        f.write(f"{i}\n")
    if i == 1:
        raise ValueError("no road here")
    if i == 2:
        raise DataError("some.csv: field 'x' is bad")
    return i + 100


def die_once(marker: str, i: int) -> int:
    """Task 1 kills its process on its first attempt (file ``marker`` absent), then succeeds; returns 10 i."""
    if i == 1 and not os.path.exists(marker):
        Path(marker).touch()
        os._exit(9)
    return 10 * i


def killed_once_then_record(marker: str, cfg, run_seed: int, episode: int):
    """``record_episode``, but episode 1's worker dies mid-task on its first attempt (``marker`` absent)."""
    from data_tools.highway.record import record_episode

    if episode == 1 and not os.path.exists(marker):
        Path(marker).touch()
        os._exit(1)
    return record_episode(cfg, run_seed, episode)
