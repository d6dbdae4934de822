"""A SUMO scene that hangs, crashes or fails (twice: one retry) costs that scene (reported), not the job."""

import os
import time

from synthetic import known_scene

from data_tools.sumo.config import SumoConfig
from data_tools.sumo.record import record_dataset
from drivebet.config import default_config_path, load_config
from drivebet.scenelog import read_scene_log


class FatalTraCIError(Exception):
    """Stands in for libsumo's error of that name."""


def hang_crash_fail_or_record(spec):
    """Scene task (run in a spawned process, so module level): scene 1 hangs, scene 2 dies hard, scene 3
    raises as libsumo does for a SUMO error; the others return a known scene at once."""
    if spec.index == 1:
        time.sleep(3600)
    if spec.index == 2:
        os._exit(3)   # like a segfault in libsumo: no result, no exception
    if spec.index == 3:
        raise FatalTraCIError("connection closed by SUMO")
    return known_scene(spec.scene_id)


def test_a_hung_a_crashed_and_a_failed_scene_are_reported_and_the_others_recorded(tmp_path, capsys):
    cfg = load_config(default_config_path("tiny/sumo.yaml"), SumoConfig)
    t0 = time.monotonic()
    metas, failures = record_dataset(cfg, 5, 0, tmp_path / "logs", workers=2, progress=False, scene_timeout_s=3.0,
                                     task=hang_crash_fail_or_record)
    assert time.monotonic() - t0 < 30                     # the hung scene did not hold the job
    assert sorted(m.scene_id for m in metas) == ["sumo-0-0000", "sumo-0-0004"]
    assert dict(failures) == {"sumo-0-0001": "timed out after 3 s (killed)",
                              "sumo-0-0002": "process died (exit code 3)",
                              "sumo-0-0003": "FatalTraCIError: connection closed by SUMO"}
    scenes, tables = read_scene_log(tmp_path / "logs")   # the job's output is complete without them
    assert [s.scene_id for s in scenes] == ["sumo-0-0000", "sumo-0-0004"]
    assert all(len(t) == 1800 for t in tables.values())
    err = capsys.readouterr().err
    for sid, reason in failures:
        assert f"scene {sid} failed: {reason}" in err
