"""Atomic writes: a job that is interrupted never leaves a file that looks finished; checked JSON reads."""

from __future__ import annotations

import glob
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from drivebet.errors import DataError


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``path`` only if the block succeeds.

    Works for a file or a folder written at the temporary path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path.parent, f".{path.name}.")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    _remove(tmp)
    try:
        yield tmp
        if path.is_dir() and tmp.is_dir():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        _remove(tmp)


STALE_KINDS = ("tmp", "old", "scratch")


def remove_stale(parent: str | os.PathLike, stem: str) -> None:
    """Remove the ``parent/<stem><kind>-<pid>[-...]`` copies (kind: tmp, old, scratch; as ``atomic_path``,
    ``make_temp_dir`` and ``drivebet.sample_writer.commit_samples`` name them) whose process no longer runs:
    what a job killed mid-write (kill -9, power loss) leaves beside its output."""
    for p in Path(parent).glob(glob.escape(stem) + "*"):
        tag = p.name[len(stem):].split("-")
        if len(tag) >= 2 and tag[0] in STALE_KINDS and tag[1].isdigit() and not _alive(int(tag[1])):
            _remove(p)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def read_json_object(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON object from ``path``; DataError naming the file when it is missing, truncated, corrupt or not
    an object."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
        raise DataError(f"{path}: unreadable JSON (missing, truncated or corrupt): {e}") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: top level is {type(data).__name__}, expected an object")
    return data


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON atomically (same object, same bytes)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def make_temp_dir(parent: str | os.PathLike, prefix: str = ".tmp-") -> Path:
    """A fresh temporary folder ``<prefix><pid>-<random>`` inside ``parent`` (same filesystem, so renames are
    atomic). With a prefix ``.NAME.<kind>-``, stale copies of dead processes beside NAME go first."""
    Path(parent).mkdir(parents=True, exist_ok=True)
    remove_stale(parent, prefix[:prefix.rfind(".") + 1])
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=parent))
