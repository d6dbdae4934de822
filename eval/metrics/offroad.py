"""Off-road: waypoints whose ego box centre lies outside the scene's drivable area (METRICS.md).

Waypoints are in the ego frame at the anchor; the road is in the world frame, so points are
moved to the world with the anchor pose first. The drivable-area test is the road
geometry's (union of lane polygons).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drivebet.errors import DataError
from drivebet.observation import to_world_frame
from drivebet.road import RoadGeometry
from drivebet.scenelog import read_scenes_index


def offroad_flags(xy: np.ndarray, anchor_pose: np.ndarray, scene_index: np.ndarray,
                  roads: Mapping[int, RoadGeometry]) -> np.ndarray:
    """(B, T) True where a waypoint lies off the drivable area of its sample's scene.

    xy (B, T, 2) ego frame, anchor_pose (B, 3) world, scene_index (B,) keys into ``roads``.
    One vectorised road query per distinct scene in the batch.
    """
    world = to_world_frame(np.asarray(xy, dtype=np.float64), np.asarray(anchor_pose, dtype=np.float64))
    out = np.zeros(world.shape[:2], dtype=bool)
    scene_index = np.asarray(scene_index)
    for scene in np.unique(scene_index):
        rows = scene_index == scene
        pts = world[rows].reshape(-1, 2)
        out[rows] = ~np.asarray(roads[int(scene)].on_road(pts), dtype=bool).reshape(-1, world.shape[1])
    return out


class SceneRoads(Mapping[int, RoadGeometry]):
    """Road geometry of each scene a samples manifest lists, read from its scene log on first use.

    ``roads[i]`` is the RoadGeometry of ``manifest["scenes"][i]``. Raises DataError naming the
    manifest field when a scene's log folder or scene entry is missing.
    """

    def __init__(self, manifest: dict[str, Any], where: str | Path):
        self._scenes = manifest["scenes"]
        self._where = str(where)
        self._logs: dict[str, dict[str, Any]] = {}
        self._cache: dict[int, RoadGeometry] = {}

    def __getitem__(self, i: int) -> RoadGeometry:
        if i not in self._cache:
            if not 0 <= i < len(self._scenes):
                raise DataError(f"{self._where}: scene_index {i} is outside manifest field 'scenes' "
                                f"({len(self._scenes)} scenes)")
            entry = self._scenes[i]
            log_dir = str(entry.get("log_dir", ""))
            if log_dir not in self._logs:
                try:
                    metas = read_scenes_index(log_dir)
                except DataError as e:
                    raise DataError(f"{self._where}: manifest field 'scenes[{i}].log_dir': {e}") from e
                self._logs[log_dir] = {m.scene_id: m for m in metas}
            meta = self._logs[log_dir].get(entry.get("scene_id"))
            if meta is None:
                raise DataError(f"{self._where}: manifest field 'scenes[{i}].scene_id' "
                                f"{entry.get('scene_id')!r} is not in {log_dir}/scenes.json")
            self._cache[i] = RoadGeometry(meta.road)
        return self._cache[i]

    def __iter__(self):
        return iter(range(len(self._scenes)))

    def __len__(self) -> int:
        return len(self._scenes)
