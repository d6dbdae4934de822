"""Scenes -> train / val / test, by scene and deterministic in (seed, scene ids)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from data_tools.build.config import SplitConfig
from drivebet.errors import DataError
from drivebet.samples import SPLITS
from drivebet.scenelog import SceneMeta

TRAIN_ONLY_SOURCES = ("dagger",)   # labels at a planner's own states: training data, never val/test


def train_only(meta: SceneMeta) -> bool:
    """Training data only, never val/test: a DAgger branch (``TRAIN_ONLY_SOURCES``), or a highway-env episode
    recorded with scripted cut-ins and slowdowns (``generator.events_seed``): traffic made aggressive on purpose,
    so the val and test splits stay natural driving and open-loop figures comparable with and without it."""
    return meta.source in TRAIN_ONLY_SOURCES or "events_seed" in meta.generator


def split_scenes(scene_ids: list[str], splits: SplitConfig, seed: int,
                 train_only: list[str] | None = None, fixed: dict[str, str] | None = None) -> dict[str, list[str]]:
    """Assign scenes to splits, deterministic in (seed, scene ids).

    Scenes are ranked by a hash of (seed, scene id); the first ``round(n * val)`` go to val,
    the next ``round(n * test)`` to test, the rest to train. With n >= 3 every split whose
    fraction is > 0 gets at least one scene (train keeps at least one unless its fraction is 0).
    ``train_only`` scenes (DAgger branches, scripted-event episodes: see ``train_only``) go to train and
    take no part in the ranking, so adding them leaves every other scene's split as it was: a DAgger
    round's test split is the round before's. ``fixed`` (scene id -> split, ``kept_splits``): those scenes keep
    that split and take no part in the ranking either, so a build that adds recordings to older ones leaves the
    older test scenes in test (ranks shift with n: without it, adding scenes moves some of them).
    """
    fixed = {s: fixed[s] for s in dict.fromkeys(scene_ids) if s in fixed} if fixed else {}
    if fixed:
        rest = split_scenes([s for s in scene_ids if s not in fixed], splits, seed, train_only)
        for sid, split in fixed.items():
            rest[split].append(sid)
        return {split: sorted(ids) for split, ids in rest.items()}
    extra = sorted(set(train_only or ()))
    if extra:
        rest = split_scenes([s for s in scene_ids if s not in set(extra)], splits, seed)
        return {**rest, "train": sorted(rest["train"] + extra)}
    n = len(scene_ids)
    ranked = sorted(scene_ids, key=lambda s: hashlib.sha256(f"{seed}/{s}".encode()).hexdigest())
    n_val, n_test = round(n * splits.val), round(n * splits.test)
    if n >= 3:
        n_val = max(n_val, 1 if splits.val > 0 else 0)
        n_test = max(n_test, 1 if splits.test > 0 else 0)
    keep_train = 1 if splits.train > 0 else 0
    while n_val + n_test > n - keep_train and n_val + n_test > 0:
        if n_val >= n_test:
            n_val -= 1
        else:
            n_test -= 1
    return {"val": sorted(ranked[:n_val]), "test": sorted(ranked[n_val:n_val + n_test]),
            "train": sorted(ranked[n_val + n_test:])}


def kept_splits(path: str | Path) -> dict[str, str]:
    """Scene id -> split of an earlier samples folder (its manifest.json, or the manifest file itself): the
    build config's ``keep_splits``. DataError naming the file and field when it is missing or malformed."""
    p = Path(path)
    p = p / "manifest.json" if p.is_dir() else p
    where = f"keep_splits: {p}"
    try:
        manifest = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(f"{where}: missing (a samples folder or its manifest.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{where}: unreadable ({e})") from None
    splits = manifest.get("splits") if isinstance(manifest, dict) else None
    if not isinstance(splits, dict):
        raise DataError(f"{where}: field 'splits' missing or not an object")
    out: dict[str, str] = {}
    for split, info in splits.items():
        ids = info.get("scenes") if isinstance(info, dict) else None
        if split not in SPLITS or not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise DataError(f"{where}: field 'splits.{split}.scenes' must be a list of scene ids of a split "
                            f"{'/'.join(SPLITS)}")
        for sid in ids:
            if out.setdefault(sid, split) != split:
                raise DataError(f"{where}: field 'splits.{split}.scenes': scene {sid!r} also in {out[sid]!r}")
    return out
