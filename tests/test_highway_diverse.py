"""``record-highway``'s ``env_ranges``: per-episode draws of the env's config (lane counts, densities) in one run."""

from pathlib import Path

import numpy as np
import pytest

import data_tools.highway.record as record
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.scenelog import read_scene_log

TINY = Path(__file__).resolve().parent.parent / "configs" / "tiny" / "highway.yaml"
RANGES = ["env_ranges={lanes_count: [2, 5], vehicles_density: [0.5, 2.5]}", "duration_s=3.0", "min_candidate_s=1.0"]


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_each_episode_draws_its_own_lane_count_and_density_and_the_road_has_it(tmp_path):
    cfg = load_config(TINY, record.HighwayRecordConfig, RANGES)
    out = tmp_path / "logs"
    record.record_highway(cfg, 6, seed=3, out=out, workers=1, progress=False)
    metas, tables = read_scene_log(out)
    lanes = []
    for episode, m in enumerate(metas):
        drawn = m.generator["env_drawn"]
        assert drawn == {k: record.drawn_env_config(cfg, 3, episode)[k] for k in ("lanes_count", "vehicles_density")}
        assert m.generator["env_draw_seed"] == record.env_draw_seed(3, episode)
        assert isinstance(drawn["lanes_count"], int) and 2 <= drawn["lanes_count"] <= 5
        assert 0.5 <= drawn["vehicles_density"] <= 2.5 and drawn["vehicles_density"] != round(drawn["vehicles_density"])
        assert len(m.road.lanes) == drawn["lanes_count"]                # the recorded road is the drawn one
        assert tables[m.scene_id]["lane_id"].max() < drawn["lanes_count"]
        # the env config's own keys stay under the draws (tiny: 8 vehicles)
        assert record.drawn_env_config(cfg, 3, episode)["vehicles_count"] == 8
        lanes.append(drawn["lanes_count"])
    assert len(set(lanes)) >= 2
    again = tmp_path / "again"
    record.record_highway(cfg, 6, seed=3, out=again, workers=2, progress=False)
    assert _files(again) == _files(out)                                  # same seed, same bytes


def test_the_draws_are_uniform_over_the_ranges():
    cfg = load_config(TINY, record.HighwayRecordConfig, RANGES)
    drawn = [record.drawn_env_config(cfg, 3, e) for e in range(400)]
    counts = np.bincount([d["lanes_count"] for d in drawn], minlength=6)
    assert counts[:2].sum() == 0 and (counts[2:] > 70).all()            # 2..5, both ends included: ~100 each
    density = np.array([d["vehicles_density"] for d in drawn])
    assert 0.5 <= density.min() < 0.55 and 2.45 < density.max() <= 2.5 and abs(density.mean() - 1.5) < 0.08


def test_without_env_ranges_nothing_is_drawn():
    cfg = load_config(TINY, record.HighwayRecordConfig)
    assert record.drawn_env_config(cfg, 0, 0) is cfg.env_config


@pytest.mark.parametrize("ranges, message", [
    ("{lanes: [2, 5]}", "env_ranges.lanes: not a config key"),
    ("{lanes_count: [5, 2]}", "env_ranges.lanes_count: expected low <= high"),
    ("{lanes_count: 3}", r"env_ranges.lanes_count: expected \[low, high\]"),
])
def test_bad_env_ranges_name_the_key(ranges, message):
    with pytest.raises(ConfigError, match=message):
        load_config(TINY, record.HighwayRecordConfig, [f"env_ranges={ranges}"])


def test_the_diverse_recording_config_loads():
    cfg = load_config(default_config_path("highway-diverse.yaml"), record.HighwayRecordConfig)
    assert cfg.env_ranges["lanes_count"] == [2, 5] and cfg.anticipate_s == 1.5
