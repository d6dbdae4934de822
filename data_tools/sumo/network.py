"""Highway networks from parameters: plain node/edge/connection XML, then netconvert.

The main road is one carriageway travelling along a reference line that starts at the
origin heading east. Edges use SUMO's default ``spreadType="right"``: an edge's shape is
the *left* border of its leftmost lane and lanes are stacked to its right (lane 0 is the
rightmost). An on-ramp merges into an extra right lane (the acceleration lane) that ends
``accel_length`` later; an off-ramp leaves from an extra right lane (the deceleration lane)
that starts ``decel_length`` before the diverge. Because every main edge shares the same
left border, lanes line up across lane-count changes.

A curved road has curvature ``kappa(s) = k sin(2 pi s / P)`` along its arc length ``s``,
so it bends one way then the other with no curvature jumps.
"""

from __future__ import annotations

import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from data_tools.sumo.config import NetworkConfig
from data_tools.sumo.sumo_home import sumo_binary
from drivebet.errors import DataError

SHAPE_STEP = 5.0  # m between edge-shape points
REF_STEP = 1.0    # m, integration step of the reference line
MAIN_PRIORITY, RAMP_PRIORITY = 3, 1


@dataclass(frozen=True)
class NetworkParams:
    """One scene's concrete network (sampled from ``NetworkConfig`` ranges)."""

    lanes: int
    length: float          # m, main road
    lane_width: float      # m
    speed_limit: float     # m/s
    curvature: float       # 1/m, signed peak curvature (0 = straight)
    bend_length: float     # m
    on_ramp: bool
    off_ramp: bool
    on_ramp_at: float
    off_ramp_at: float
    ramp_length: float
    ramp_offset: float
    ramp_speed: float
    accel_length: float
    decel_length: float

    def to_json(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(self).items()}

    @property
    def merge_s(self) -> float:
        """Arc length of the on-ramp merge (start of the acceleration lane)."""
        return max(self.on_ramp_at * self.length, self.ramp_length)

    @property
    def diverge_s(self) -> float:
        """Arc length of the off-ramp diverge (end of the deceleration lane)."""
        return self.off_ramp_at * self.length


@dataclass(frozen=True)
class Network:
    """A built network: the net file and the routes through it (route name -> edge ids)."""

    net_file: Path
    main_edges: tuple[str, ...]
    lanes_of: dict[str, int]  # edge id -> lane count
    routes: dict[str, tuple[str, ...]]


def sample_network(cfg: NetworkConfig, rng: np.random.Generator) -> NetworkParams:
    """Draw one scene's network from the config ranges (draw order fixed for reproducibility)."""
    lanes = int(rng.integers(cfg.lanes[0], cfg.lanes[1] + 1))
    length = float(rng.uniform(*cfg.length))
    lane_width = float(rng.uniform(*cfg.lane_width))
    speed_limit = float(rng.uniform(*cfg.speed_limit))
    curved = bool(rng.random() < cfg.curved)
    k = float(rng.uniform(*cfg.curvature)) * float(rng.choice([-1.0, 1.0]))
    bend_length = float(rng.uniform(*cfg.bend_length))
    on_ramp = bool(rng.random() < cfg.on_ramp)
    off_ramp = bool(rng.random() < cfg.off_ramp)
    return NetworkParams(lanes=lanes, length=length, lane_width=lane_width, speed_limit=speed_limit,
                         curvature=k if curved else 0.0, bend_length=bend_length, on_ramp=on_ramp,
                         off_ramp=off_ramp, on_ramp_at=cfg.on_ramp_at, off_ramp_at=cfg.off_ramp_at,
                         ramp_length=cfg.ramp_length, ramp_offset=cfg.ramp_offset, ramp_speed=cfg.ramp_speed,
                         accel_length=cfg.accel_length, decel_length=cfg.decel_length)


def reference_line(p: NetworkParams, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 2) and headings (M,) rad of the main road's left border at arc lengths ``s`` (M,) m."""
    s_max = float(max(np.max(s), p.length + p.ramp_length))
    grid = np.arange(0.0, s_max + REF_STEP, REF_STEP)
    if p.curvature == 0.0:
        theta = np.zeros_like(grid)
    else:
        w = 2.0 * np.pi / p.bend_length
        theta = p.curvature / w * (1.0 - np.cos(w * grid))  # integral of k sin(w s)
    dx, dy = np.cos(theta), np.sin(theta)
    # trapezoidal integration of the unit tangent
    x = np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]) * REF_STEP)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]) * REF_STEP)])
    pts = np.stack([np.interp(s, grid, x), np.interp(s, grid, y)], axis=-1)
    return pts, np.interp(s, grid, theta)


def _offset_line(p: NetworkParams, s: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Points (M, 2) ``right`` (M,) metres to the right of the reference line at ``s``."""
    pts, theta = reference_line(p, s)
    normal_right = np.stack([np.sin(theta), -np.cos(theta)], axis=-1)
    return pts + normal_right * right[:, None]


def _samples(a: float, b: float) -> np.ndarray:
    return np.linspace(a, b, max(2, int(np.ceil((b - a) / SHAPE_STEP)) + 1))


def _ease(u: np.ndarray) -> np.ndarray:
    """Smoothstep 0 -> 1 with zero slope at both ends (ramps meet the road tangentially)."""
    return u * u * (3.0 - 2.0 * u)


def _shape(pts: np.ndarray) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)


def network_xml(p: NetworkParams) -> tuple[str, str, str, dict[str, tuple[str, ...]], dict[str, int]]:
    """Plain-XML (nodes, edges, connections) of the network, its routes, and every edge's lane
    count (main edges first, in travel order)."""
    cuts, nodes, edges, connections, main_edges, lanes_of = _main_road(p)
    routes = {"main": tuple(main_edges)}
    lanes = dict(zip(main_edges, lanes_of, strict=True))
    _add_ramps(p, cuts, main_edges, nodes, edges, connections, routes, lanes)
    wrap = '<?xml version="1.0" encoding="UTF-8"?>\n<{0}>\n{1}\n</{0}>\n'
    return (wrap.format("nodes", "\n".join(nodes)), wrap.format("edges", "\n".join(edges)),
            wrap.format("connections", "\n".join(connections)), routes, lanes)


def _main_road(p: NetworkParams) -> tuple[list[float], list[str], list[str], list[str], list[str], list[int]]:
    """The main road cut into edges where ramps meet it: (cut arc lengths, node / edge / connection XML lines,
    edge ids in travel order, their lane counts)."""
    # main-road nodes: (arc length, lanes of the edge that starts there)
    cuts = {0.0, p.length}
    if p.on_ramp:
        cuts |= {p.merge_s, p.merge_s + p.accel_length}
    if p.off_ramp:
        cuts |= {p.diverge_s - p.decel_length, p.diverge_s}
    cuts = sorted(cuts)
    node_xy, _ = reference_line(p, np.array(cuts))

    def extra_lane(a: float, b: float) -> bool:
        acc = p.on_ramp and p.merge_s <= a and b <= p.merge_s + p.accel_length
        dec = p.off_ramp and p.diverge_s - p.decel_length <= a and b <= p.diverge_s
        return acc or dec

    nodes = [f'    <node id="m{i}" x="{x:.3f}" y="{y:.3f}"/>' for i, (x, y) in enumerate(node_xy)]
    edges, connections = [], []
    main_edges, lanes_of = [], []
    for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        eid = f"main{i}"
        n = p.lanes + int(extra_lane(a, b))
        pts, _ = reference_line(p, _samples(a, b))
        edges.append(f'    <edge id="{eid}" from="m{i}" to="m{i + 1}" numLanes="{n}" speed="{p.speed_limit:.3f}" '
                     f'width="{p.lane_width:.3f}" priority="{MAIN_PRIORITY}" shape="{_shape(pts)}"/>')
        main_edges.append(eid)
        lanes_of.append(n)
    # main-to-main connections: keep the left border aligned, so with one extra lane on the
    # right, lane j of the narrower edge is lane j + 1 of the wider one.
    for i in range(len(main_edges) - 1):
        n_from, n_to = lanes_of[i], lanes_of[i + 1]
        shift = n_to - n_from
        for j in range(n_from):
            if 0 <= j + shift < n_to:
                connections.append(f'    <connection from="{main_edges[i]}" to="{main_edges[i + 1]}" '
                                   f'fromLane="{j}" toLane="{j + shift}"/>')
    return cuts, nodes, edges, connections, main_edges, lanes_of


def _add_ramps(p: NetworkParams, cuts: list[float], main_edges: list[str], nodes: list[str], edges: list[str],
               connections: list[str], routes: dict[str, tuple[str, ...]], lanes: dict[str, int]) -> None:
    """Append the on- and off-ramp (when the network has them) to the XML lines, routes and lane counts."""
    merge_i = cuts.index(p.merge_s) if p.on_ramp else None
    diverge_i = cuts.index(p.diverge_s) if p.off_ramp else None
    if p.on_ramp:
        s = _samples(p.merge_s - p.ramp_length, p.merge_s)
        right = p.lanes * p.lane_width + p.ramp_offset * _ease((p.merge_s - s) / p.ramp_length)
        pts = _offset_line(p, s, right)
        nodes.append(f'    <node id="on0" x="{pts[0, 0]:.3f}" y="{pts[0, 1]:.3f}"/>')
        edges.append(f'    <edge id="on_ramp" from="on0" to="m{merge_i}" numLanes="1" speed="{p.ramp_speed:.3f}" '
                     f'width="{p.lane_width:.3f}" priority="{RAMP_PRIORITY}" shape="{_shape(pts)}"/>')
        connections.append(f'    <connection from="on_ramp" to="{main_edges[merge_i]}" fromLane="0" toLane="0"/>')
        routes["ramp"] = ("on_ramp", *main_edges[merge_i:])
        lanes["on_ramp"] = 1
    if p.off_ramp:
        s = _samples(p.diverge_s, p.diverge_s + p.ramp_length)
        right = p.lanes * p.lane_width + p.ramp_offset * _ease((s - p.diverge_s) / p.ramp_length)
        pts = _offset_line(p, s, right)
        nodes.append(f'    <node id="off0" x="{pts[-1, 0]:.3f}" y="{pts[-1, 1]:.3f}"/>')
        edges.append(f'    <edge id="off_ramp" from="m{diverge_i}" to="off0" numLanes="1" speed="{p.ramp_speed:.3f}" '
                     f'width="{p.lane_width:.3f}" priority="{RAMP_PRIORITY}" shape="{_shape(pts)}"/>')
        connections.append(f'    <connection from="{main_edges[diverge_i - 1]}" to="off_ramp" fromLane="0" toLane="0"/>')
        routes["exit"] = (*main_edges[:diverge_i], "off_ramp")
        lanes["off_ramp"] = 1
        if p.on_ramp:
            routes["ramp_exit"] = ("on_ramp", *main_edges[merge_i:diverge_i], "off_ramp")


def build_network(p: NetworkParams, folder: str | Path) -> Network:
    """Write the plain XML into ``folder`` and run netconvert; DataError with its message on failure."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    nod, edg, con, routes, lanes = network_xml(p)
    files = {"nod": folder / "net.nod.xml", "edg": folder / "net.edg.xml", "con": folder / "net.con.xml"}
    for key, text in zip(("nod", "edg", "con"), (nod, edg, con), strict=True):
        files[key].write_text(text)
    net_file = folder / "net.net.xml"
    cmd = [str(sumo_binary("netconvert")), "--node-files", str(files["nod"]), "--edge-files", str(files["edg"]),
           "--connection-files", str(files["con"]), "--output-file", str(net_file),
           "--offset.disable-normalization", "true", "--no-turnarounds", "true", "--no-warnings", "true"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0 or not net_file.is_file():
        raise DataError(f"{files['edg']}: netconvert failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return Network(net_file=net_file, main_edges=routes["main"], lanes_of=lanes, routes=routes)

