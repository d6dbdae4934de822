"""Locating the SUMO installation (the ``eclipse-sumo`` wheel) and importing libsumo safely.

``import libsumo`` on its own points SUMO_HOME at a folder without the ``bin/`` tools, so
``sumo`` (the wheel that ships netconvert and friends) is imported first and its folder
exported as SUMO_HOME before libsumo is loaded.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType

from drivebet.errors import DataError


def sumo_home() -> Path:
    """The SUMO installation folder (holding bin/), exported as SUMO_HOME."""
    try:
        import sumo
    except ImportError as e:
        raise DataError("the eclipse-sumo package is not installed (pip install eclipse-sumo)") from e
    os.environ["SUMO_HOME"] = str(sumo.SUMO_HOME)
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    """Path of a SUMO tool (netconvert, sumo, ...); DataError if it is missing."""
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise DataError(f"{path}: SUMO tool {name!r} not found")
    return path


def import_libsumo() -> ModuleType:
    """The libsumo module, imported after SUMO_HOME is set."""
    sumo_home()
    import libsumo

    return libsumo
