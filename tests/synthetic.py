"""Synthetic scene logs for tests (importable as ``synthetic`` from any test module).

The generators live in ``data_tools.synthetic`` (the data benchmark uses them too); this
module adds the test-facing shortcuts. The known scene: a straight eastbound 3-lane road
(lane i centred at y = 3.5 i, lane 0 rightmost), 30 s at 10 Hz; agent 0 (the ego, x0 = 50 m,
25 m/s) changes left from lane 0 to lane 1 over frames 100..140; agent 1 is 30 m ahead in
lane 0, agent 2 60 m ahead in lane 0 (behind agent 1), agent 3 in lane 1 starts 20 m behind
at 24 m/s, agent 4 is a 12 m truck 40 m ahead in lane 2 that changes right to lane 1 over
frames 200..240, agent 5 is 150 m ahead in lane 2.
"""

from __future__ import annotations

from pathlib import Path

from data_tools.synthetic import (  # noqa: F401  (re-exported for tests)
    KNOWN_EGO_X0,
    KNOWN_SPECS,
    AgentSpec,
    known_scene,
    random_scene,
    scene_from_specs,
    straight_road,
    write_log,
)


def write_known_log(folder: str | Path, n_scenes: int = 4, n_frames: int = 300) -> Path:
    """A scene-log folder of ``n_scenes`` copies of the known scene (ids known-000, known-001, ...)."""
    return write_log(folder, [known_scene(f"known-{i:03d}", n_frames) for i in range(n_scenes)])
