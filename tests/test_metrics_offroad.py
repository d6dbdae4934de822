"""Off-road: waypoints moved to the world with the anchor pose and tested against the scene's lanes."""

import numpy as np
import pytest

from drivebet.errors import DataError
from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road, SceneMeta, write_scenes_index
from eval.metrics import SceneRoads, offroad_flags


def _road() -> Road:
    # two 4 m lanes along +x at y = 0 and y = 4: drivable y in [-2, 6], x in [0, 1000]
    return Road(lanes=[Lane(0, np.array([[0.0, 0.0], [1000.0, 0.0]]), 4.0),
                       Lane(1, np.array([[0.0, 4.0], [1000.0, 4.0]]), 4.0)])


def test_offroad_flags_use_the_anchor_pose():
    xy = np.array([[[10.0, 0.0], [10.0, 7.0]],      # anchor facing +x at (100, 0): y 0 on, y 7 off
                   [[0.0, 3.0], [10.0, 0.0]]])      # anchor facing +y at (500, 4): (497, 4) on, (500, 14) off
    pose = np.array([[100.0, 0.0, 0.0], [500.0, 4.0, np.pi / 2]])
    flags = offroad_flags(xy, pose, np.array([0, 0]), {0: RoadGeometry(_road())})
    assert flags.tolist() == [[False, True], [False, True]]


def test_offroad_flags_pick_each_samples_own_scene():
    shifted = Road(lanes=[Lane(0, np.array([[0.0, 100.0], [1000.0, 100.0]]), 4.0)])
    roads = {0: RoadGeometry(_road()), 3: RoadGeometry(shifted)}
    xy = np.zeros((2, 1, 2))
    pose = np.array([[50.0, 0.0, 0.0], [50.0, 0.0, 0.0]])
    assert offroad_flags(xy, pose, np.array([0, 3]), roads).tolist() == [[False], [True]]


def test_scene_roads_read_the_road_from_the_scene_log(tmp_path):
    meta = SceneMeta(scene_id="s0", source="test", dt=0.1, n_frames=1, road=_road(), ego_candidates=[0])
    write_scenes_index(tmp_path / "log", [meta])
    manifest = {"scenes": [{"scene_id": "s0", "source": "test", "log_dir": str(tmp_path / "log")},
                           {"scene_id": "gone", "source": "test", "log_dir": str(tmp_path / "log")},
                           {"scene_id": "s0", "source": "test", "log_dir": str(tmp_path / "nowhere")}]}
    roads = SceneRoads(manifest, tmp_path / "samples")
    assert roads[0].on_road(np.array([[10.0, 5.0], [10.0, 6.5]])).tolist() == [True, False]
    with pytest.raises(DataError, match=r"scenes\[1\].scene_id"):
        roads[1]
    with pytest.raises(DataError, match=r"scenes\[2\].log_dir"):
        roads[2]
    with pytest.raises(DataError, match="scene_index 5"):
        roads[5]
