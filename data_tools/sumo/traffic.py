"""Traffic for a generated highway: a vType distribution and flows, as a SUMO route file.

The vType distribution mixes car-following models (Krauss, IDM, EIDM) and LC2013
lane-change parameters; each scene draws its own ``car_types`` car and ``truck_types``
truck types from the config ranges. Main-road demand is given by density (veh/km/lane,
converted to a flow at the expected free speed) or directly in veh/h/lane; arrivals are
Poisson (``period="exp(rate)"``), drawn by SUMO from its ``--seed``. With ``initial_fill``
the road also starts populated at that density, so a short warm-up suffices.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from data_tools.sumo.config import TrafficConfig, VehicleClassConfig
from data_tools.sumo.network import Network, NetworkParams

SPEED_FACTOR_BOUNDS = (0.5, 1.6)  # per-vehicle speedFactor is clipped to this
FILL_MIN_SPACING = 25.0           # m between initially inserted vehicles in one lane (> a truck + gap)
FILL_EXIT_DISTANCE = 600.0        # m, an initially inserted vehicle exits only if this far before the diverge
# LC2013 attribute name -> VehicleClassConfig field
LC_ATTRS = {"lcStrategic": "lc_strategic", "lcCooperative": "lc_cooperative", "lcSpeedGain": "lc_speed_gain",
            "lcKeepRight": "lc_keep_right", "lcAssertive": "lc_assertive", "lcImpatience": "lc_impatience"}


@dataclass(frozen=True)
class TrafficParams:
    """One scene's demand (sampled from ``TrafficConfig`` ranges)."""

    flow_per_lane: float  # veh/h/lane entering the main road
    density: float        # veh/km/lane of the initial fill
    ramp_flow: float      # veh/h on the on-ramp
    exit_share: float     # share of vehicles routed to the off-ramp
    truck_share: float

    def to_json(self) -> dict:
        return {k: round(v, 6) for k, v in asdict(self).items()}


def sample_traffic(cfg: TrafficConfig, net: NetworkParams, rng: np.random.Generator) -> TrafficParams:
    """Draw one scene's demand; a density becomes a flow at the mean desired car speed, at most
    ``capacity_per_lane``."""
    density = float(rng.uniform(*cfg.density))
    if cfg.flow_per_lane is None:
        free_speed = net.speed_limit * float(np.mean(cfg.car.speed_factor))  # m/s
        # free-flow branch of the fundamental diagram, capped at capacity: more cannot enter
        flow = min(density * free_speed * 3.6, cfg.capacity_per_lane)  # veh/km * km/h
    else:
        flow = float(rng.uniform(*cfg.flow_per_lane))
    return TrafficParams(flow_per_lane=flow, density=density, ramp_flow=float(rng.uniform(*cfg.ramp_flow)),
                         exit_share=float(rng.uniform(*cfg.exit_share)),
                         truck_share=float(rng.uniform(*cfg.truck_share)))


def _vtype(type_id: str, vc: VehicleClassConfig, model: str, probability: float, rng: np.random.Generator) -> str:
    def draw(rng_pair: tuple[float, float]) -> float:
        return float(rng.uniform(*rng_pair))

    attrs = {"id": type_id, "vClass": vc.vclass, "carFollowModel": model, "probability": f"{probability:.6f}",
             "length": f"{draw(vc.length):.3f}", "width": f"{draw(vc.width):.3f}",
             "maxSpeed": f"{draw(vc.max_speed):.3f}", "accel": f"{draw(vc.accel):.3f}",
             "decel": f"{draw(vc.decel):.3f}", "tau": f"{draw(vc.tau):.3f}", "minGap": f"{draw(vc.min_gap):.3f}"}
    sigma = draw(vc.sigma)  # drawn for every model so the draw sequence does not depend on the model
    if model != "IDM":  # IDM has no driver-imperfection term
        attrs["sigma"] = f"{sigma:.3f}"
    lo, hi = SPEED_FACTOR_BOUNDS
    attrs["speedFactor"] = f"normc({draw(vc.speed_factor):.4f},{vc.speed_dev:.4f},{lo},{hi})"
    for attr, name in LC_ATTRS.items():
        attrs[attr] = f"{draw(getattr(vc, name)):.3f}"
    # No sideways creep while standing: SUMO turns a standing vehicle's angle towards its
    # lateral motion, which would spin its box.
    attrs["lcMaxSpeedLatStanding"] = "0"
    return "        <vType " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>"


def vtype_distribution(cfg: TrafficConfig, tp: TrafficParams, rng: np.random.Generator) -> str:
    """XML of the ``<vTypeDistribution id="mix">`` of one scene."""
    names = list(cfg.car_following)
    weights = np.array([cfg.car_following[n] for n in names], dtype=np.float64)
    weights /= weights.sum()
    lines = ['    <vTypeDistribution id="mix">']
    for prefix, vc, count, share in (("car", cfg.car, cfg.car_types, 1.0 - tp.truck_share),
                                     ("truck", cfg.truck, cfg.truck_types, tp.truck_share)):
        for i in range(count):
            model = str(names[int(rng.choice(len(names), p=weights))])
            line = _vtype(f"{prefix}{i}", vc, model, share / count, rng)  # drawn even if unused: same draws
            if share > 0.0:
                lines.append(line)
    lines.append("    </vTypeDistribution>")
    return "\n".join(lines)


def _fill_vehicles(p: NetworkParams, tp: TrafficParams, network: Network, edge_length: dict[str, float],
                   rng: np.random.Generator) -> list[str]:
    """Vehicles inserted at t = 0 along the main road at the scene density, each routed from its
    edge to the road's end (or, with probability ``exit_share`` if at least ``FILL_EXIT_DISTANCE``
    before the diverge, to the off-ramp).

    Per lane, gaps are ``FILL_MIN_SPACING`` plus an exponential. They are listed front to back:
    each is then inserted behind vehicles already placed, so ``departSpeed="max"`` adapts its
    speed to its leader; listed back to front, a fast follower would block every insertion
    ahead of it.
    """
    mean_spacing = 1000.0 / tp.density
    min_spacing = min(FILL_MIN_SPACING, 0.8 * mean_spacing)
    exit_route = network.routes.get("exit")
    # only vehicles far enough upstream exit: one placed just before the diverge in a left lane
    # could not reach the deceleration lane and would stop there, jamming the road
    exit_edges = exit_route[:-1] if exit_route is not None else ()
    edge_start = np.concatenate([[0.0], np.cumsum([edge_length[e] for e in network.main_edges])])
    diverge = float(edge_start[len(exit_edges)]) if exit_route is not None else 0.0
    placed = []
    for i, edge in enumerate(network.main_edges):
        length = edge_length[edge]
        first_lane = 1 if network.lanes_of[edge] > p.lanes else 0  # extra right lanes start empty
        for lane in range(first_lane, network.lanes_of[edge]):
            n_max = int(length / min_spacing) + 2
            gaps = min_spacing + rng.exponential(mean_spacing - min_spacing, size=n_max)
            pos = rng.uniform(0.0, mean_spacing) + np.concatenate([[0.0], np.cumsum(gaps[:-1])])
            pos = pos[pos < length - 1.0]
            exits = rng.random(len(pos)) < tp.exit_share
            exits &= edge_start[i] + pos < diverge - FILL_EXIT_DISTANCE
            for x, to_exit in zip(pos, exits, strict=True):
                route = exit_route[i:] if to_exit else network.main_edges[i:]
                placed.append((i, float(x), lane, " ".join(route)))
    placed.sort(key=lambda v: (-v[0], -v[1], v[2]))  # front to back
    return [f'    <vehicle id="fill.{k}" type="mix" depart="0.00" departLane="{lane}" departPos="{x:.2f}" '
            f'departSpeed="max">\n        <route edges="{edges}"/>\n    </vehicle>'
            for k, (_, x, lane, edges) in enumerate(placed)]


def routes_xml(cfg: TrafficConfig, p: NetworkParams, tp: TrafficParams, network: Network,
               edge_length: dict[str, float], end_s: float, initial_fill: bool, rng: np.random.Generator) -> str:
    """The whole route file: vTypes, routes, optional initial vehicles, Poisson flows until ``end_s``."""
    parts = ['<?xml version="1.0" encoding="UTF-8"?>', "<routes>", vtype_distribution(cfg, tp, rng)]
    parts += [f'    <route id="{name}" edges="{" ".join(edges)}"/>' for name, edges in network.routes.items()]
    if initial_fill:
        parts += _fill_vehicles(p, tp, network, edge_length, rng)
    main_rate = tp.flow_per_lane * p.lanes / 3600.0  # veh/s
    flows = {"main": main_rate, "ramp": tp.ramp_flow / 3600.0}
    if "exit" in network.routes:
        flows = {"main": main_rate * (1.0 - tp.exit_share), "exit": main_rate * tp.exit_share,
                 "ramp": flows["ramp"] * (1.0 - tp.exit_share), "ramp_exit": flows["ramp"] * tp.exit_share}
    for name, rate in flows.items():
        if name in network.routes and rate > 0.0:
            lane = '"0"' if name.startswith("ramp") else '"random"'
            parts.append(f'    <flow id="{name}" type="mix" route="{name}" begin="0" end="{end_s:.1f}" '
                         f'period="exp({rate:.6f})" departLane={lane} departSpeed="max"/>')
    parts.append("</routes>")
    return "\n".join(parts) + "\n"

