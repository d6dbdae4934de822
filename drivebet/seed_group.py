"""A seed group: one training config trained once per seed, each run in its own folder.

``drivebet train --seeds 0 1 2 --out OUT`` writes the runs ``OUT/seed-0``, ``OUT/seed-1``, ... and, once every
one is complete, ``OUT/seeds.json``::

    {"format": "drivebet-seed-group", "version": 1, "seeds": [0, 1, 2], "runs": ["seed-0", "seed-1", "seed-2"]}

``runs[i]`` is the folder (relative to OUT) of the run trained with ``train.seed = seeds[i]``. A folder without
``seeds.json`` is not a group (yet): evaluation commands name it only once every run has finished.
"""

from __future__ import annotations

from pathlib import Path

from drivebet.errors import DataError
from drivebet.io import read_json_object, write_json

SEED_GROUP_FILE = "seeds.json"
FORMAT = "drivebet-seed-group"
VERSION = 1


def seed_run_name(seed: int) -> str:
    """The folder name of seed ``seed``'s run inside a group: ``seed-S``."""
    return f"seed-{seed}"


def is_seed_group(folder: str | Path) -> bool:
    """Whether ``folder`` holds a ``seeds.json`` (valid or not)."""
    return (Path(folder) / SEED_GROUP_FILE).is_file()


def write_seed_group(folder: str | Path, seeds: list[int]) -> Path:
    """Write ``folder/seeds.json`` (atomically) for the runs ``seed-S`` of ``seeds``, in that order; its path."""
    path = Path(folder) / SEED_GROUP_FILE
    write_json(path, {"format": FORMAT, "version": VERSION, "seeds": list(seeds),
                      "runs": [seed_run_name(s) for s in seeds]})
    return path


def read_seed_group(folder: str | Path) -> list[tuple[int, Path]]:
    """(seed, run folder) of every run of the group in ``folder``, in the file's order; a DataError naming
    ``seeds.json`` and the field when the file is unreadable, of another format or version, lists seeds that
    are not distinct integers >= 0, runs that do not match them one to one, or a run folder that is missing."""
    path = Path(folder) / SEED_GROUP_FILE
    data = read_json_object(path)
    if data.get("format") != FORMAT:
        raise DataError(f"{path}: field 'format' is {data.get('format')!r}, expected {FORMAT!r}")
    if data.get("version") != VERSION:
        raise DataError(f"{path}: field 'version' is {data.get('version')!r}, expected {VERSION}")
    seeds, runs = data.get("seeds"), data.get("runs")
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise DataError(f"{path}: field 'seeds' is {seeds!r}, expected a non-empty list of integers >= 0")
    if len(set(seeds)) != len(seeds):
        raise DataError(f"{path}: field 'seeds' lists a seed twice: {seeds}")
    if not isinstance(runs, list) or len(runs) != len(seeds) or not all(isinstance(r, str) for r in runs):
        raise DataError(f"{path}: field 'runs' is {runs!r}, expected {len(seeds)} folder names, one per seed")
    out = []
    for seed, run in zip(seeds, runs, strict=True):
        if Path(run).name != run or not (Path(folder) / run).is_dir():
            raise DataError(f"{path}: field 'runs' names {run!r} (seed {seed}), which is no folder in {folder}")
        out.append((seed, Path(folder) / run))
    return out
