"""``drivebet data verify PATH``: check a samples, scene-log or run folder against its file list.

Every file ``files.json`` lists must be there with the listed size and sha256
(``drivebet.integrity.verify_folder``; a run's ``checkpoint/`` is checked against its own list).
Each bad file is printed by name (missing, size differs, sha256 differs), files the list does not
name as warnings. Exit 0 when every listed file is intact, 2 otherwise (and for a folder without
a file list, or one that is no drivebet folder).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from drivebet.errors import DataError
from drivebet.integrity import FILE_LIST, verify_folder

# marker file -> what the folder is (first match wins: a run folder has no manifest or scene index)
KINDS = (("manifest.json", "samples folder"), ("scenes.json", "scene-log folder"), ("config.json", "run folder"))


def folder_kind(path: Path) -> str:
    """Which kind of drivebet folder ``path`` is, by the file that marks it; DataError when none."""
    if not path.is_dir():
        raise DataError(f"{path}: not found (expected a samples, scene-log or run folder)")
    for marker, kind in KINDS:
        if (path / marker).is_file():
            return kind
    raise DataError(f"{path}: neither a samples folder (manifest.json), a scene-log folder (scenes.json) nor a "
                    f"run folder (config.json)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, help="a samples, scene-log or run folder")
    parser.add_argument("--sizes-only", action="store_true",
                        help="check sizes only, not sha256 (fast: no file is read)")


def run(args: argparse.Namespace) -> int:
    path = args.path
    kind = folder_kind(path)
    try:
        checked, findings = verify_folder(path, hashes=not args.sizes_only)
    except DataError as e:
        raise DataError(f"{kind} {e}") from None
    bad = [f for f in findings if f.bad]
    for f in findings:
        print(f"{'BAD ' if f.bad else 'warn'} {path / f.path}: {f.problem}")
    what = "sizes" if args.sizes_only else "sizes and sha256"
    if bad:
        print(f"{path}: {len(bad)} of {checked} listed files damaged ({kind}, {what} against {FILE_LIST})")
        return 2
    extra = len(findings) - len(bad)
    print(f"{path}: all {checked} listed files intact ({kind}, {what} checked"
          f"{f'; {extra} unlisted file(s)' if extra else ''})")
    return 0
