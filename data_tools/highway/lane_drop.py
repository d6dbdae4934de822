"""``drivebet-lane-drop-v0``: a straight highway whose right lane ends (3 -> 2 lanes), registered with gymnasium.

highway-env ships no lane drop, so this is highway-fast-v0 (``HighwayEnvFast``: its traffic, its speeds, its
other vehicles checking no collisions among themselves) on a road of its own: lanes 0 and 1 (highway-env
counts from the left) run on, lane 2 ends ``drop_distance`` m (drawn per episode from the env's seeded
generator) ahead of the ego, which starts in it at ``ego_x`` m; a ``LaneEnd`` block as wide as the lane stands
at its end, as merge-v0 puts an ``Obstacle`` at the end of its acceleration lane. All three lanes are one road
edge, so a vehicle in lane 2 may change into lane 1 (MOBIL's side lanes); lane 2 is ``forbidden`` (as
merge-v0's ramp), so nobody changes into it; and every vehicle's IDM brakes for the block (``Road.neighbour_vehicles`` searches ``road.objects``). Past
the end there is no lane: the drivable area (union of lane polygons, flat caps) stops there.
"""

from __future__ import annotations

import gymnasium as gym
from highway_env import utils
from highway_env.envs.highway_env import HighwayEnvFast
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Obstacle

ENV_ID = "drivebet-lane-drop-v0"


class LaneEnd(Obstacle):
    """The block at the end of a dropped lane: 2 m long, as wide as the lane."""

    LENGTH = 2.0
    WIDTH = StraightLane.DEFAULT_WIDTH


class LaneDropEnv(HighwayEnvFast):
    """highway-fast-v0 traffic on 3 straight lanes whose right one ends ahead of the ego (module docstring)."""

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({
            "lanes_count": 3,
            "drop_distance": [150.0, 300.0],   # m from the ego's start to the end of the right lane
            "ego_x": 100.0,                    # m along the road where the ego starts, in the right lane
            "ego_speed": 25.0,                 # m/s, highway-env's ego start speed
            "road_length": 3000.0,             # m of the lanes that go on
            "clear_before_end": 30.0,          # m before the end where no vehicle starts in the ending lane
        })
        return cfg

    @property
    def drop_lane(self) -> tuple[str, str, int]:
        """highway-env index of the lane that ends (the rightmost)."""
        return ("0", "1", int(self.config["lanes_count"]) - 1)

    def _create_road(self) -> None:
        """Straight lanes 0 .. n-1, the last ending ``drop_distance`` ahead of the ego with a LaneEnd there."""
        n, width = int(self.config["lanes_count"]), StraightLane.DEFAULT_WIDTH
        lo, hi = self.config["drop_distance"]
        self.drop_x = float(self.config["ego_x"]) + float(self.np_random.uniform(lo, hi))
        c, s, none = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        net = RoadNetwork()
        for i in range(n):
            end = self.drop_x if i == n - 1 else float(self.config["road_length"])
            lines = [c if i == 0 else s, c if i == n - 1 else none]
            # nobody changes into the ending lane (``forbidden``, as merge-v0's ramp): MOBIL would move traffic
            # into it beside and past its end
            net.add_lane("0", "1", StraightLane([0.0, i * width], [end, i * width], line_types=lines,
                                                forbidden=i == n - 1, speed_limit=30))
        self.road = Road(network=net, np_random=self.np_random, record_history=self.config["show_trajectories"])
        self.road.objects.append(LaneEnd(self.road, net.get_lane(self.drop_lane).position(self.drop_x, 0.0)))

    def _create_vehicles(self) -> None:
        """The ego in the ending lane at ``ego_x``, then ``vehicles_count`` vehicles ahead of it as highway-env
        spawns them (``create_random``, ``vehicles_density``); one that would start in the ending lane within
        ``clear_before_end`` m of its end or past it starts in a lane that goes on instead."""
        lane = self.road.network.get_lane(self.drop_lane)
        x = float(self.config["ego_x"])
        ego = self.action_type.vehicle_class(self.road, lane.position(x, 0.0), lane.heading_at(x),
                                             float(self.config["ego_speed"]))
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)
        cls = utils.class_from_path(self.config["other_vehicles_type"])
        spacing = 1 / self.config["vehicles_density"]
        latest = self.drop_x - float(self.config["clear_before_end"])
        for _ in range(int(self.config["vehicles_count"])):
            v = cls.create_random(self.road, spacing=spacing)
            s, lateral = lane.local_coordinates(v.position)
            if abs(lateral) < 0.5 * lane.width and s > latest:     # placed in the ending lane, too far on
                v = cls.create_random(self.road, lane_id=int(self.np_random.integers(self.drop_lane[2])),
                                      spacing=spacing)
            v.randomize_behavior()
            v.check_collisions = False
            self.road.vehicles.append(v)


def register() -> None:
    """Register ``ENV_ID`` with gymnasium (once per process)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=f"{__name__}:LaneDropEnv")


register()
