"""``drivebet data import-highd``: highD recordings (NN_*.csv) -> a scene-log folder.

Each recording is read and validated (``data_tools.highd.format``), resampled to 10 Hz in the
world frame and cut into scenes (``data_tools.highd.convert``). Recordings are independent
tasks (``drivebet.parallel``: local processes or Ray), so any ``--workers`` / ``--backend``
gives the same bytes. The whole folder is written under a
temporary name and renamed when every recording converted: a bad file (one-line error naming
file, line and column) leaves nothing at ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from data_tools.highd.convert import HighDImportConfig, recording_scenes
from data_tools.highd.format import find_recordings, read_recording, recording_paths
from drivebet import parallel
from drivebet.cliargs import add_set_argument, positive_int
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.io import atomic_path
from drivebet.scenelog import SceneMeta, write_scenes_index


def data_folder(root: str | Path) -> Path:
    """The folder holding the NN_*.csv files: ``root`` itself, or ``root/data`` (highD's own layout)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: highD folder not found")
    if not find_recordings(root) and find_recordings(root / "data"):
        return root / "data"
    return root


def parse_recordings(text: str | None) -> list[int] | None:
    """``"1,2,5"`` -> [1, 2, 5]; None -> None (every recording found)."""
    if text is None:
        return None
    try:
        values = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise ConfigError(f"--recordings: {text!r} is not a comma-separated list of recording numbers") from None
    if not values or min(values) < 0:
        raise ConfigError(f"--recordings: {text!r} must name recording numbers >= 0")
    return values


def _recording_scenes(root: Path, number: int, cfg: HighDImportConfig) -> list[tuple[SceneMeta, pd.DataFrame]]:
    """Task: read and convert one recording; its scenes' metas and agent tables, for the driver to write."""
    return list(recording_scenes(read_recording(root, number), cfg))


def import_highd(root: str | Path, out: str | Path, recordings: list[int] | None = None,
                 cfg: HighDImportConfig | None = None, workers: int = 1, progress: bool = True,
                 backend: parallel.Backend | None = None) -> list[SceneMeta]:
    """Import recordings (default: all in ``root``) into scene-log folder ``out`` (replaced atomically).

    One task per recording on ``backend`` (default: ``workers`` local processes); this process
    writes the scenes as they come back, in recording order (same bytes for any backend)."""
    cfg = cfg or HighDImportConfig()
    root, out = data_folder(root), Path(out)
    numbers = find_recordings(root) if recordings is None else recordings
    if not numbers:
        raise DataError(f"{root}: no NN_recordingMeta.csv found (expected highD's data folder)")
    for n in numbers:
        for path in recording_paths(root, n).values():
            if not path.is_file():
                raise DataError(f"{path}: missing (recording {n} needs NN_recordingMeta.csv, NN_tracksMeta.csv, "
                                f"NN_tracks.csv)")
    if out.exists() and not (out.is_dir() and ((out / "scenes.json").is_file() or not any(out.iterdir()))):
        raise DataError(f"{out}: exists and is not a scene-log folder; refusing to replace it")
    tasks = [parallel.Task(f"{n:02d}", _recording_scenes, (root, n, cfg)) for n in numbers]
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        metas, failures = parallel.write_scene_outcomes(
            parallel.run_tasks(tasks, backend or parallel.Backend("local", workers), "import-highd", "recording",
                               progress), tmp, "recording")
        write_scenes_index(tmp, metas)
    parallel.raise_failures("recording(s)", failures)
    return metas


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", required=True, help="highD folder holding NN_recordingMeta.csv, NN_tracksMeta.csv, "
                        "NN_tracks.csv (or its parent with a data/ sub-folder)")
    parser.add_argument("--out", required=True, help="scene-log folder to write")
    parser.add_argument("--recordings", default=None, metavar="N,N,...",
                        help="recording numbers to import, e.g. 1,2,3 (default: every recording in --root)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="recordings converted in parallel; output is identical for any value (default 1)")
    parallel.add_backend_arguments(parser, "recording")
    parser.add_argument("--config", default=str(default_config_path("highd.yaml")),
                        help="import config YAML (default: configs/highd.yaml)")
    add_set_argument(parser, "scene_s=120")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, HighDImportConfig, args.overrides)
    metas = import_highd(args.root, args.out, parse_recordings(args.recordings), cfg,
                         progress=not args.no_progress, backend=parallel.backend_from_args(args))
    recordings = sorted({m.generator["recording"] for m in metas})
    states = sum(m.extra["states"] for m in metas)
    egos = sum(len(m.ego_candidates) for m in metas)
    minutes = sum(m.n_frames for m in metas) / 600.0
    print(f"imported {len(recordings)} highD recording(s) into {len(metas)} scenes ({egos} tracks, {states} "
          f"vehicle states at 10 Hz, {minutes:.1f} scene-minutes) to {args.out}")
    return 0
