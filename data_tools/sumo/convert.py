"""SUMO conventions -> drivebet world frame.

SUMO's network coordinates are already x east, y north in metres (netconvert runs with
``--offset.disable-normalization``, so they are exactly the generated geometry). Two
things differ from drivebet:

- a vehicle's position is the centre of its *front bumper*, not of its box;
- its angle is a compass bearing in degrees: 0 = north, clockwise positive.

So ``yaw = pi/2 - radians(angle)`` and ``centre = front - length/2 * (cos yaw, sin yaw)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivebet.scenelog import Lane, Road


def compass_to_yaw(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO compass angle (deg, 0 = north, clockwise) -> yaw (rad, CCW from +x east) in (-pi, pi]."""
    yaw = np.pi / 2.0 - np.radians(np.asarray(angle_deg, dtype=np.float64))
    return np.arctan2(np.sin(yaw), np.cos(yaw))


def front_to_centre(front_xy: np.ndarray, yaw: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Front-bumper centre (N, 2) m, yaw (N,) rad, length (N,) m -> box centre (N, 2) m."""
    half = 0.5 * np.asarray(length, dtype=np.float64)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    return np.asarray(front_xy, dtype=np.float64) - half[:, None] * heading


def road_from_net(net_file: str | Path) -> tuple[Road, dict[str, int], dict[str, float]]:
    """The net's normal lanes as a drivebet Road, plus lookups for the recorder.

    Each lane's centre polyline is extended through the junction (internal) lane that leads
    to its successor, so the lanes cover junction areas too and the drivable area has no
    gaps. Returns ``(road, lane_id_of, edge_length)``: ``lane_id_of`` maps every SUMO lane
    id to a Road lane id (an internal lane to the lane whose extension it is);
    ``edge_length`` maps each normal edge to its length in metres. Road lanes are ordered by
    SUMO lane id, so the numbering is the same on every run.
    """
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    normal = sorted((ln for e in net.getEdges(withInternal=False) for ln in e.getLanes()), key=lambda ln: ln.getID())
    lanes, lane_id_of = [], {}
    for i, ln in enumerate(normal):
        points = [np.asarray(ln.getShape(), dtype=np.float64)[:, :2]]
        lane_id_of[ln.getID()] = i
        for conn in ln.getOutgoing()[:1]:  # generated highways have at most one successor per lane
            via = conn.getViaLaneID()
            if via:
                points.append(np.asarray(net.getLane(via).getShape(), dtype=np.float64)[1:, :2])
                lane_id_of[via] = i
        lanes.append(Lane(lane_id=i, centerline=np.concatenate(points), width=float(ln.getWidth()), name=ln.getID()))
    edge_length = {e.getID(): float(e.getLength()) for e in net.getEdges(withInternal=False)}
    return Road(lanes=lanes), lane_id_of, edge_length
