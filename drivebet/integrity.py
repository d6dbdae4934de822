"""File lists: every dataset and model folder names each of its files with its size and sha256.

A finished folder (samples, scene log, run or checkpoint) holds ``files.json``, written last by
``write_file_list``::

    {"format": "drivebet-files", "version": 1,
     "files": {"<relative path>": {"sha256": "<64 hex digits>", "size": <bytes>}, ...},
     "unlisted": ["<top-level name>", ...]}

``files`` covers every regular file below the folder except ``files.json`` itself and the
top-level entries named in ``unlisted`` (a run's growing ``log.jsonl``, its ``checkpoint/``
sub-folder, which has a file list of its own). Keys are sorted and nothing in it depends on the
time, so the same folder gives the same bytes.

Readers wrap their reads in ``checked_read``: sizes always (one ``stat`` per file), sha256 too
when the environment sets ``DRIVEBET_VERIFY=1`` (or a caller passes ``hashes=True``). A folder without ``files.json`` (written before file lists existed, or by
hand) is read without checks. ``verify_folder`` checks a whole folder (``drivebet data verify``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivebet.errors import DataError
from drivebet.io import write_json

FILE_LIST = "files.json"
FORMAT = "drivebet-files"
VERSION = 1
HASH_ENV = "DRIVEBET_VERIFY"  # "1" (or on, true, yes): loaders check every file's sha256 as well as its size
_CHUNK = 1 << 20


def sha256_of(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes, as 64 hex digits."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()


def _listed_paths(folder: Path, unlisted: tuple[str, ...]) -> list[str]:
    """Relative POSIX paths of the regular files below ``folder`` the list covers, sorted."""
    found = []
    for dirpath, dirnames, filenames in os.walk(folder):
        rel = Path(dirpath).relative_to(folder)
        if rel == Path("."):
            dirnames[:] = [d for d in dirnames if d not in unlisted]
            filenames = [f for f in filenames if f not in unlisted and f != FILE_LIST]
        found += [(rel / f).as_posix() for f in filenames if (Path(dirpath) / f).is_file()]
    return sorted(found)


def write_file_list(folder: str | os.PathLike, unlisted: tuple[str, ...] = ()) -> Path:
    """Write ``folder/files.json`` (atomically) listing every file below ``folder`` with its size and sha256,
    except the top-level entries ``unlisted`` (recorded by name); returns its path."""
    folder = Path(folder)
    files = {rel: {"size": (folder / rel).stat().st_size, "sha256": sha256_of(folder / rel)}
             for rel in _listed_paths(folder, unlisted)}
    path = folder / FILE_LIST
    write_json(path, {"format": FORMAT, "version": VERSION, "files": files, "unlisted": sorted(unlisted)})
    return path


def read_file_list(folder: str | os.PathLike) -> dict[str, Any] | None:
    """The content of ``folder/files.json`` (checked), or None when the folder has none. DataError naming
    the file and field when it is unreadable or malformed. Cached per file version (path, size, mtime)."""
    path = Path(folder) / FILE_LIST
    try:
        st = path.stat()
    except OSError:  # no such file, or ``folder`` is no folder
        return None
    return _read_checked(str(path), st.st_size, st.st_mtime_ns, st.st_ino)


@functools.lru_cache(maxsize=64)
def _read_checked(path: str, size: int, mtime_ns: int, inode: int) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
        raise DataError(f"{path}: unreadable JSON (truncated or corrupt): {e}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise DataError(f"{path}: field 'format' is {got!r}, expected {FORMAT!r}")
    if data.get("version") != VERSION:
        raise DataError(f"{path}: field 'version' is {data.get('version')!r}, expected {VERSION}")
    files, unlisted = data.get("files"), data.get("unlisted", [])
    if not isinstance(files, dict):
        raise DataError(f"{path}: field 'files' must be an object of path -> {{size, sha256}}")
    for rel, entry in files.items():
        ok = (isinstance(entry, dict) and isinstance(entry.get("size"), int) and entry["size"] >= 0
              and isinstance(entry.get("sha256"), str) and len(entry["sha256"]) == 64)
        if not ok:
            raise DataError(f"{path}: field 'files.{rel}' must be {{\"size\": bytes, \"sha256\": 64 hex digits}}, "
                            f"got {entry!r}")
    if not (isinstance(unlisted, list) and all(isinstance(n, str) for n in unlisted)):
        raise DataError(f"{path}: field 'unlisted' must be a list of names")
    return data


def hashes_requested() -> bool:
    """Whether ``DRIVEBET_VERIFY`` asks loaders to check sha256 as well as sizes."""
    return os.environ.get(HASH_ENV, "").strip().lower() in ("1", "on", "true", "yes")


def listing_problem(folder: str | os.PathLike, names: list[str] | tuple[str, ...],
                    hashes: bool | None = None) -> str | None:
    """``"<path>: <what differs>"`` for the first of files ``names`` (paths relative to ``folder``) whose size
    (and, with ``hashes``, default ``hashes_requested()``, sha256) differs from ``folder/files.json``, else None.
    Nothing is checked without a list, nor for a file it does not name (a run folder's new best model in the
    moment before its list is rewritten; ``verify_folder`` warns about those) or a missing one (the reader
    reports it)."""
    listing = read_file_list(folder)
    if listing is None:
        return None
    hashes = hashes_requested() if hashes is None else hashes
    for rel in names:
        entry = listing["files"].get(rel)
        exists = (Path(folder) / rel).is_file()
        problem = None if entry is None or not exists else _problem(Path(folder), rel, entry, hashes)
        if problem is not None:
            return f"{Path(folder) / rel}: {problem}"
    return None


@contextmanager
def checked_read(folder: str | os.PathLike, names: list[str] | tuple[str, ...],
                 hashes: bool | None = None) -> Iterator[None]:
    """Wrap a loader's read of files ``names`` of ``folder``: DataError naming the first file whose size (or
    requested sha256) differs from ``files.json`` (``listing_problem``). The read still runs first, so that
    a reader's own error (the column, field or row) is kept, with the difference added to it."""
    problem = listing_problem(folder, names, hashes)
    if problem is None:
        yield
        return
    try:
        yield
    except DataError as e:
        raise DataError(f"{e} (and {problem})") from None
    raise DataError(problem)


def _problem(folder: Path, rel: str, entry: dict[str, Any], hashes: bool) -> str | None:
    """What is wrong with one file against its list entry, or None."""
    path = folder / rel
    if not path.is_file():
        return f"missing (listed in {folder / FILE_LIST})"
    size = path.stat().st_size
    if size != entry["size"]:
        return (f"size differs: {size} bytes, {folder / FILE_LIST} lists {entry['size']} "
                f"(truncated or changed after it was written)")
    if hashes:
        digest = sha256_of(path)
        if digest != entry["sha256"]:
            return f"sha256 differs: {digest[:12]}..., {folder / FILE_LIST} lists {entry['sha256'][:12]}... (corrupt)"
    return None


@dataclass
class Finding:
    """One file ``verify_folder`` reports: ``bad`` (missing, size or hash differs) or a warning (unlisted)."""

    path: str
    problem: str
    bad: bool


def verify_folder(folder: str | os.PathLike, hashes: bool = True) -> tuple[int, list[Finding]]:
    """Check every file ``folder/files.json`` lists (size, and sha256 with ``hashes``), warn about files it
    does not list, and verify the sub-folders it leaves unlisted that hold a file list of their own.

    Returns (files checked, findings; paths relative to ``folder``). DataError when ``folder`` has no
    ``files.json``."""
    folder = Path(folder)
    listing = read_file_list(folder)
    if listing is None:
        raise DataError(f"{folder}: has no file list ({FILE_LIST}): it was written before drivebet listed files, "
                        f"or not by drivebet; write it again to get one")
    findings = [Finding(rel, p, True) for rel, entry in sorted(listing["files"].items())
                if (p := _problem(folder, rel, entry, hashes)) is not None]
    unlisted = tuple(listing["unlisted"])
    findings += [Finding(rel, f"not in {FILE_LIST} (extra file)", False)
                 for rel in _listed_paths(folder, unlisted) if rel not in listing["files"]]
    checked = len(listing["files"])
    for name in unlisted:
        if (folder / name / FILE_LIST).is_file():
            n, inner = verify_folder(folder / name, hashes)
            checked += n
            findings += [Finding(f"{name}/{f.path}", f.problem, f.bad) for f in inner]
    return checked, findings
