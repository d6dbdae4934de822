"""Record one SUMO scene with libsumo: network + traffic from the seed, simulate, convert.

A scene runs headless at ``recording.dt`` (0.1 s). After ``warmup_s`` every vehicle on the
road is subscribed to (position, angle, speed, lane) and new departures are subscribed as
they appear; each step reads all results in one ``getAllSubscriptionResults`` call and
appends them to flat lists, converted to numpy arrays once at the end. Lane changes are
continuous (``--lanechange.duration``), so a lane change moves the box sideways over
seconds instead of jumping a lane width in one step. Vehicles that teleport or collide
while recorded are dropped whole: their tracks are not physical. Each recorded state also
reads the vehicle's lane-change state towards both sides (``getLaneChangeState``, as its model
computed it) and logs a change it wants for speed gain, strategy or keeping right but that is
blocked as the scene log's ``refused_wish`` (``refused_wish_codes``).

libsumo holds one simulation per process, so ``record_scene_task`` is meant to run in a
fresh process per scene (``data_tools.sumo.record``); a SUMO crash then ends only that scene.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from itertools import repeat
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from data_tools.sumo.config import SumoConfig
from data_tools.sumo.convert import compass_to_yaw, front_to_centre, road_from_net
from data_tools.sumo.network import build_network, sample_network
from data_tools.sumo.sumo_home import import_libsumo, sumo_binary
from data_tools.sumo.traffic import routes_xml, sample_traffic
from drivebet.config import to_dict
from drivebet.scenelog import (
    AGENT_TYPES,
    REFUSED_LEFT,
    REFUSED_NONE,
    REFUSED_RIGHT,
    Road,
    SceneMeta,
    agents_frame,
)

# SUMO lane-change state bits (``traci.constants`` LCA_*: MSLaneChanger's bitset, the same in every SUMO release)
LCA_LEFT, LCA_RIGHT = 1 << 1, 1 << 2
LCA_STRATEGIC, LCA_SPEEDGAIN, LCA_KEEPRIGHT = 1 << 3, 1 << 5, 1 << 6
LCA_BLOCKED = (1 << 9) | (1 << 10) | (1 << 11) | (1 << 12) | (1 << 14) | (1 << 28)  # by leader / follower either
# side, insufficient space or speed (traci.constants.LCA_BLOCKED)
LCA_UNKNOWN = 1 << 30
WISH_REASONS = LCA_STRATEGIC | LCA_SPEEDGAIN | LCA_KEEPRIGHT  # changes a driver wants (not cooperative ones)


def refused_wish_codes(left_state: np.ndarray, right_state: np.ndarray) -> np.ndarray:
    """(N,) int8 scene-log ``refused_wish`` from SUMO lane-change states towards the left (direction +1) and
    the right (-1): 1 when the left state wants a change left (LCA_LEFT) for speed gain, strategy or keeping
    right and is LCA_BLOCKED, else 2 when the right state wants one right and is blocked, else 0. A negative
    or LCA_UNKNOWN state (not computed this step) wants nothing."""
    def refused(state: np.ndarray, side: int) -> np.ndarray:
        state = np.asarray(state, dtype=np.int64)
        known = (state >= 0) & (state & LCA_UNKNOWN == 0)
        return known & (state & side != 0) & (state & WISH_REASONS != 0) & (state & LCA_BLOCKED != 0)
    return np.where(refused(left_state, LCA_LEFT), REFUSED_LEFT,
                    np.where(refused(right_state, LCA_RIGHT), REFUSED_RIGHT, REFUSED_NONE)).astype(np.int8)


@dataclass(frozen=True)
class SceneSpec:
    """What one scene is made from: its id, its seed (numpy draws and SUMO --seed), the config."""

    scene_id: str
    seed: int
    config: SumoConfig
    run_seed: int = 0
    index: int = 0


@dataclass
class SceneRecording:
    """A recorded scene: its metadata, its agent table and timing figures.

    ``timing``: build_s (network + routes), simulate_s (SUMO start, warm-up and recording),
    record_loop_s / record_loop_cpu_s (wall-clock / CPU seconds of the recording loop alone),
    convert_s (arrays -> table), states (count).
    """

    meta: SceneMeta
    agents: pd.DataFrame
    timing: dict[str, float] = field(default_factory=dict)


@dataclass
class _Tracks:
    """Flat per-state lists filled during the simulation loop, plus per-vehicle statics."""

    frame: list[int] = field(default_factory=list)
    agent: list[int] = field(default_factory=list)
    front: list[tuple[float, float]] = field(default_factory=list)
    angle: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    lane: list[int] = field(default_factory=list)
    lc_left: list[int] = field(default_factory=list)   # lane-change state towards the left (getLaneChangeState, +1)
    lc_right: list[int] = field(default_factory=list)  # towards the right (-1)
    agent_of: dict[str, int] = field(default_factory=dict)
    length: list[float] = field(default_factory=list)
    width: list[float] = field(default_factory=list)
    kind: list[int] = field(default_factory=list)
    dropped: set[str] = field(default_factory=set)


def scene_id(run_seed: int, index: int) -> str:
    """``sumo-<seed>-<scene:04d>``."""
    return f"sumo-{run_seed}-{index:04d}"


def scene_seed(run_seed: int, index: int) -> int:
    """A scene's own seed, derived from the run seed and its index (fits SUMO's int --seed)."""
    return int(np.random.SeedSequence([run_seed, index]).generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)


def sumo_args(net_file: Path, routes_file: Path, seed: int, cfg: SumoConfig) -> list[str]:
    """The sumo command line of a scene."""
    rec = cfg.recording
    return [str(sumo_binary("sumo")), "--net-file", str(net_file), "--route-files", str(routes_file),
            "--step-length", f"{rec.dt}", "--seed", str(seed),
            "--lanechange.duration", f"{rec.lanechange_duration}",
            "--time-to-teleport", f"{rec.time_to_teleport}",
            "--end", f"{rec.warmup_s + rec.duration_s + 1.0}",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"]


def _subscribe(sumo: Any, vids: Any, tracks: _Tracks, variables: tuple[int, ...]) -> None:
    """Subscribe new vehicles and record their static size and type (once per vehicle)."""
    truck = AGENT_TYPES["truck"]
    for vid in vids:
        if vid in tracks.agent_of:
            continue
        sumo.vehicle.subscribe(vid, variables)
        tracks.agent_of[vid] = len(tracks.length)
        tracks.length.append(sumo.vehicle.getLength(vid))
        tracks.width.append(sumo.vehicle.getWidth(vid))
        tracks.kind.append(truck if sumo.vehicle.getVehicleClass(vid) == "truck" else AGENT_TYPES["car"])


def _simulate(sumo: Any, cfg: SumoConfig, lane_id_of: dict[str, int]) -> tuple[_Tracks, int, float, float]:
    """Run warm-up and recording; returns the filled tracks, the number of frames and the
    wall-clock and CPU seconds of the recording loop."""
    rec = cfg.recording
    variables = (sumo.VAR_POSITION, sumo.VAR_ANGLE, sumo.VAR_SPEED, sumo.VAR_LANE_ID)
    read = itemgetter(*variables)
    n_frames = int(round(rec.duration_s / rec.dt))
    tracks = _Tracks()
    sumo.simulationStep(rec.warmup_s)
    t0, cpu0 = time.perf_counter(), time.process_time()
    _subscribe(sumo, sumo.vehicle.getIDList(), tracks, variables)
    for f in range(n_frames):
        if f > 0:
            sumo.simulationStep()
            _subscribe(sumo, sumo.simulation.getDepartedIDList(), tracks, variables)
            tracks.dropped.update(sumo.simulation.getStartingTeleportIDList())
            tracks.dropped.update(sumo.simulation.getCollidingVehiclesIDList())
        results = sumo.vehicle.getAllSubscriptionResults()
        if not results:
            continue
        front, angle, speed, lane = zip(*map(read, results.values()), strict=True)
        tracks.frame.extend(repeat(f, len(results)))
        tracks.agent.extend(map(tracks.agent_of.__getitem__, results))
        tracks.front.extend(front)
        tracks.angle.extend(angle)
        tracks.speed.extend(speed)
        tracks.lane.extend(map(lane_id_of.get, lane, repeat(-1)))
        lc_state = sumo.vehicle.getLaneChangeState
        tracks.lc_left.extend(lc_state(v, 1)[0] for v in results)
        tracks.lc_right.extend(lc_state(v, -1)[0] for v in results)
    return tracks, n_frames, time.perf_counter() - t0, time.process_time() - cpu0


def _columns(tracks: _Tracks, dt: float) -> dict[str, np.ndarray]:
    """Scene-log columns (box centre, yaw, velocity, ...) of every kept state."""
    agent = np.asarray(tracks.agent, dtype=np.int32)
    dropped = np.array([tracks.agent_of[v] for v in tracks.dropped if v in tracks.agent_of], dtype=np.int32)
    keep = ~np.isin(agent, dropped)
    agent = agent[keep]
    frame = np.asarray(tracks.frame, dtype=np.int32)[keep]
    front = np.asarray(tracks.front, dtype=np.float64).reshape(-1, 2)[keep]
    speed = np.asarray(tracks.speed, dtype=np.float64)[keep]
    length = np.asarray(tracks.length, dtype=np.float64)[agent]
    yaw = compass_to_yaw(np.asarray(tracks.angle, dtype=np.float64)[keep])
    centre = front_to_centre(front, yaw, length)
    return {"frame": frame, "t": frame * dt, "agent_id": agent, "x": centre[:, 0], "y": centre[:, 1], "yaw": yaw,
            "speed": speed, "vx": speed * np.cos(yaw), "vy": speed * np.sin(yaw), "length": length,
            "width": np.asarray(tracks.width, dtype=np.float64)[agent],
            "agent_type": np.asarray(tracks.kind, dtype=np.int8)[agent],
            "lane_id": np.asarray(tracks.lane, dtype=np.int32)[keep],
            "refused_wish": refused_wish_codes(np.asarray(tracks.lc_left, dtype=np.int64)[keep],
                                               np.asarray(tracks.lc_right, dtype=np.int64)[keep])}


def lane_changes(agent: np.ndarray, frame: np.ndarray, lane_id: np.ndarray, road: Road) -> tuple[int, int]:
    """(left, right) lane changes: consecutive states of one agent on two lanes of the same SUMO edge.

    SUMO lane index 0 is the rightmost lane, so a higher index after the change is a left change.
    """
    if len(agent) < 2:
        return 0, 0
    edge_of = {}
    edge = np.array([edge_of.setdefault(ln.name.rsplit("_", 1)[0], len(edge_of)) for ln in road.lanes])
    index = np.array([int(ln.name.rsplit("_", 1)[1]) for ln in road.lanes])
    order = np.lexsort((frame, agent))
    a, lane = agent[order], lane_id[order]
    l0, l1 = lane[:-1], lane[1:]
    known = (a[1:] == a[:-1]) & (l0 >= 0) & (l1 >= 0) & (l0 != l1)
    same_edge = known & (edge[np.maximum(l0, 0)] == edge[np.maximum(l1, 0)])
    left = same_edge & (index[np.maximum(l1, 0)] > index[np.maximum(l0, 0)])
    return int(left.sum()), int((same_edge & ~left).sum())


def record_scene(spec: SceneSpec, workdir: str | Path) -> SceneRecording:
    """Generate, simulate and convert one scene; SUMO's files go to ``workdir``.

    Must run in a process with no other libsumo simulation (see module docstring).
    """
    cfg, workdir = spec.config, Path(workdir)
    t0 = time.perf_counter()
    rng = np.random.default_rng(spec.seed)
    net_params = sample_network(cfg.network, rng)
    traffic = sample_traffic(cfg.traffic, net_params, rng)
    network = build_network(net_params, workdir)
    road, lane_id_of, edge_length = road_from_net(network.net_file)
    routes_file = workdir / "routes.rou.xml"
    end_s = cfg.recording.warmup_s + cfg.recording.duration_s
    routes_file.write_text(routes_xml(cfg.traffic, net_params, traffic, network, edge_length, end_s,
                                      cfg.recording.initial_fill, rng))
    sumo = import_libsumo()
    t1 = time.perf_counter()
    sumo.start(sumo_args(network.net_file, routes_file, spec.seed, cfg))
    try:
        tracks, n_frames, loop_s, loop_cpu_s = _simulate(sumo, cfg, lane_id_of)
        version = str(sumo.getVersion()[1])
    finally:
        sumo.close()
    t2 = time.perf_counter()
    dt = cfg.recording.dt
    columns = _columns(tracks, dt)
    agents = agents_frame(columns, spec.scene_id)
    counts = np.bincount(columns["agent_id"], minlength=len(tracks.length))
    min_frames = int(round(cfg.recording.min_track_s / dt)) + 1
    left, right = lane_changes(columns["agent_id"], columns["frame"], columns["lane_id"], road)
    meta = SceneMeta(
        scene_id=spec.scene_id, source="sumo", dt=dt, n_frames=n_frames, road=road,
        ego_candidates=np.flatnonzero(counts >= min_frames).tolist(), seed=spec.seed,
        generator={"run_seed": spec.run_seed, "scene_index": spec.index, "sumo_version": version,
                   "network": net_params.to_json(), "traffic": traffic.to_json(),
                   "config": {k: v for k, v in to_dict(cfg).items() if k != "scenes"}},
        extra={"vehicles": int((counts > 0).sum()), "states": len(agents),
               "dropped_agents": sorted(tracks.agent_of[v] for v in tracks.dropped if v in tracks.agent_of),
               "lane_changes_left": left, "lane_changes_right": right})
    t3 = time.perf_counter()
    timing = {"build_s": t1 - t0, "simulate_s": t2 - t1, "record_loop_s": loop_s, "record_loop_cpu_s": loop_cpu_s,
              "convert_s": t3 - t2,
              "states": float(len(tracks.frame))}
    return SceneRecording(meta=meta, agents=agents, timing=timing)


def record_scene_task(spec: SceneSpec) -> tuple[SceneMeta, pd.DataFrame]:
    """Task body (``drivebet.parallel``, in a fresh process): record ``spec`` with SUMO's files in a
    temporary folder; returns its metadata and agent table for the driver to write."""
    with tempfile.TemporaryDirectory(prefix=f"{spec.scene_id}-") as tmp:
        rec = record_scene(spec, tmp)
    return rec.meta, rec.agents
