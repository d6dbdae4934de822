"""observation.lane_ends off (the default): ``data build`` writes the bytes the builder of ``REFERENCE`` (the commit
before lane ends existed) writes, on the known scene and a recorded lane drop (a road where a lane does end)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from data_tools.build.config import BuildConfig
from data_tools.build.pipeline import build_samples
from data_tools.highway.lane_drop import ENV_ID as LANE_DROP
from data_tools.highway.record import HighwayRecordConfig, record_highway
from drivebet.config import default_config_path, load_config

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = "0209f1c19966f1059870f5f5f4b345943738e447"
_BUILD = textwrap.dedent("""
    import sys
    from pathlib import Path
    import data_tools.build.pipeline as pipeline
    from data_tools.build.config import BuildConfig
    from drivebet.config import load_config
    assert pipeline.__file__.startswith(sys.argv[1]), pipeline.__file__
    cfg = load_config(sys.argv[2], BuildConfig)
    pipeline.build_samples([Path(p) for p in sys.argv[4:]], Path(sys.argv[3]), cfg, progress=False)
""")


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}


def test_off_builds_the_samples_of_before_byte_for_byte(known_log, tmp_path):
    archive = _git("archive", REFERENCE, "drivebet", "data_tools")
    if archive.returncode:
        pytest.skip(f"commit {REFERENCE[:7]} is not in this checkout: {archive.stderr.decode().strip()}")
    ref = tmp_path / "reference"
    ref.mkdir()
    subprocess.run(["tar", "-x", "-C", str(ref)], input=archive.stdout, check=True)
    config = tmp_path / "samples.yaml"                      # the tiny build config of then
    config.write_bytes(_git("show", f"{REFERENCE}:configs/tiny/samples.yaml").stdout)
    rec = load_config(default_config_path("tiny/highway.yaml"), HighwayRecordConfig)
    rec = dataclasses.replace(rec, env_id=LANE_DROP, env_config={"vehicles_count": 8}, duration_s=10.0)
    record_highway(rec, 2, 3, tmp_path / "lane_drop", progress=False)
    logs = [known_log, tmp_path / "lane_drop"]
    env = {**os.environ, "PYTHONPATH": str(ref)}
    subprocess.run([sys.executable, "-c", _BUILD, str(ref), str(config), str(tmp_path / "before"), *map(str, logs)],
                   env=env, check=True, cwd=tmp_path)
    cfg = load_config(config, BuildConfig)
    assert cfg.observation.lane_ends is False
    build_samples(logs, tmp_path / "now", cfg, progress=False)
    before, now = _files(tmp_path / "before"), _files(tmp_path / "now")
    assert sorted(now) == sorted(before) and "train/ego_state.npy" in now
    assert [k for k in now if now[k] != before[k]] == []
