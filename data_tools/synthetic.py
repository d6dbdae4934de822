"""Synthetic scene logs with known agents: a straight road, constant-speed cars, scripted lane changes.

Used by the tests (samples whose objects and target are known by construction) and by the
data benchmark (``random_scene``: many agents, no simulator needed). Not a data source for
training: real data comes from highway-env and SUMO.

The road runs east (+x) from x = 0 to ``road_length`` with ``n_lanes`` lanes of width
``lane_width``; lane i has its centre at y = i * lane_width, so lane 0 is the rightmost lane
in the direction of travel and its ``lane_id`` is i.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from drivebet.scenelog import Lane, Road, SceneMeta, agents_frame, write_scene_agents, write_scenes_index

LANE_WIDTH = 3.5
DT = 0.1


@dataclass
class AgentSpec:
    """One scripted agent: starts in ``lane`` at ``x0`` (m) and drives east at ``speed`` (m/s).

    With ``change_frame`` >= 0 it moves to ``change_to`` over ``change_frames`` frames
    (smoothstep lateral profile). It exists from ``first_frame`` to ``last_frame`` (inclusive).
    """

    lane: int
    x0: float
    speed: float
    length: float = 4.5
    width: float = 1.9
    truck: bool = False
    change_frame: int = -1
    change_to: int = -1
    change_frames: int = 40
    first_frame: int = 0
    last_frame: int | None = None


def straight_road(n_lanes: int = 3, lane_width: float = LANE_WIDTH, road_length: float = 2000.0) -> Road:
    """An eastbound straight road; lane i centred at y = i * lane_width (0 = rightmost)."""
    return Road([Lane(i, np.array([[0.0, i * lane_width], [road_length, i * lane_width]]), lane_width, f"lane{i}")
                 for i in range(n_lanes)])


def agent_track(spec: AgentSpec, n_frames: int, dt: float = DT,
                lane_width: float = LANE_WIDTH) -> dict[str, np.ndarray]:
    """World-frame track of one scripted agent at frames first..last: scene-log columns (no ids)."""
    last = n_frames - 1 if spec.last_frame is None else min(spec.last_frame, n_frames - 1)
    frame = np.arange(spec.first_frame, last + 1)
    t = frame * dt
    x = spec.x0 + spec.speed * t
    y0 = spec.lane * lane_width
    if spec.change_frame >= 0:
        u = np.clip((frame - spec.change_frame) / spec.change_frames, 0.0, 1.0)
        dy = (spec.change_to - spec.lane) * lane_width
        y = y0 + dy * (3 * u**2 - 2 * u**3)
        inside = (u > 0) & (u < 1)
        vy = np.where(inside, dy * 6 * u * (1 - u) / (spec.change_frames * dt), 0.0)
    else:
        y, vy = np.full(frame.size, y0), np.zeros(frame.size)
    vx = np.full(frame.size, spec.speed)
    return {
        "frame": frame, "t": t, "x": x, "y": y, "yaw": np.arctan2(vy, vx), "speed": np.hypot(vx, vy),
        "vx": vx, "vy": vy, "length": np.full(frame.size, spec.length), "width": np.full(frame.size, spec.width),
        "agent_type": np.full(frame.size, 1 if spec.truck else 0),
        "lane_id": np.clip(np.round(y / lane_width), 0, None).astype(int),
    }


def scene_from_specs(scene_id: str, specs: list[AgentSpec], n_frames: int, n_lanes: int = 3,
                     source: str = "synthetic", seed: int = 0, recorded_ego: int = 0) -> tuple[SceneMeta, pd.DataFrame]:
    """A scene (metadata, agent table) from scripted agents; agent ids are the spec positions."""
    tracks = [agent_track(s, n_frames) for s in specs]
    cols = {k: np.concatenate([tr[k] for tr in tracks]) for k in tracks[0]}
    cols["agent_id"] = np.concatenate([np.full(tr["frame"].size, i) for i, tr in enumerate(tracks)])
    meta = SceneMeta(scene_id=scene_id, source=source, dt=DT, n_frames=n_frames, road=straight_road(n_lanes),
                     ego_candidates=list(range(len(specs))), seed=seed, recorded_ego=recorded_ego,
                     generator={"kind": source, "n_agents": len(specs)})
    return meta, agents_frame(cols, scene_id)


# The known scene (agent id: role). The ego (0) starts in lane 0 at x = 50 m and changes to
# lane 1 over frames 100..140; 1 is 30 m ahead of it in lane 0, 2 is 60 m ahead in lane 0
# (behind 1: occluded), 3 runs in lane 1, 20 m behind at t = 0 and 1 m/s slower, 4 is a truck
# 40 m ahead in lane 2 that changes right to lane 1 over frames 200..240, 5 is 150 m ahead
# (outside a 100 m perception range).
KNOWN_EGO_X0 = 50.0
KNOWN_SPECS = [
    AgentSpec(lane=0, x0=KNOWN_EGO_X0, speed=25.0, change_frame=100, change_to=1),
    AgentSpec(lane=0, x0=KNOWN_EGO_X0 + 30.0, speed=25.0),
    AgentSpec(lane=0, x0=KNOWN_EGO_X0 + 60.0, speed=25.0),
    AgentSpec(lane=1, x0=KNOWN_EGO_X0 - 20.0, speed=24.0),
    AgentSpec(lane=2, x0=KNOWN_EGO_X0 + 40.0, speed=25.0, length=12.0, width=2.5, truck=True,
              change_frame=200, change_to=1),
    AgentSpec(lane=2, x0=KNOWN_EGO_X0 + 150.0, speed=25.0),
]


def known_scene(scene_id: str = "known-000", n_frames: int = 300) -> tuple[SceneMeta, pd.DataFrame]:
    """The documented scene above: 30 s on a straight 3-lane road."""
    return scene_from_specs(scene_id, KNOWN_SPECS, n_frames)


def random_scene(scene_id: str, n_agents: int = 40, n_frames: int = 600, n_lanes: int = 3,
                 seed: int = 0) -> tuple[SceneMeta, pd.DataFrame]:
    """Random constant-speed traffic with random left/right lane changes (for benchmarks)."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(0, n_lanes, n_agents)
    step = rng.choice([-1, 1], n_agents)
    change_to = np.where((lane + step < 0) | (lane + step >= n_lanes), lane - step, lane + step)
    changes = rng.random(n_agents) < 0.5
    specs = [AgentSpec(lane=int(lane[i]), x0=float(rng.uniform(0, 40 * n_agents / n_lanes)),
                       speed=float(rng.uniform(20, 32)), truck=i % 7 == 0,
                       length=12.0 if i % 7 == 0 else 4.5, width=2.5 if i % 7 == 0 else 1.9,
                       change_frame=int(rng.integers(0, n_frames)) if changes[i] else -1,
                       change_to=int(change_to[i]), first_frame=int(rng.integers(0, n_frames // 4)))
             for i in range(n_agents)]
    return scene_from_specs(scene_id, specs, n_frames, n_lanes, source="synthetic-random", seed=seed)


def write_log(folder: str | Path, scenes: list[tuple[SceneMeta, pd.DataFrame]]) -> Path:
    """Write scenes as a scene-log folder (agent tables first, ``scenes.json`` last)."""
    for meta, df in scenes:
        write_scene_agents(folder, meta.scene_id, df)
    write_scenes_index(folder, [m for m, _ in scenes])
    return Path(folder)
