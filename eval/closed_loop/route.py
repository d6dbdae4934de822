"""Route commands: the navigation command a route hands a command-conditioned planner at each replan.

A planner trained with ``encoder.use_command`` reads keep / left / right (the samples' hindsight labels: the
ego's net lane change over the plan's horizon) or free (the planner decides). ``--planner NAME+route=RUN``
drives it with the command of the route, what a navigation system knows, instead of free at every replan:

- on a highway-env road (``eval closed-loop``, ``eval scenarios``) the route is the road's lane graph ahead:
  when the ego's lane ends within ``RouteConfig.lane_end_m`` m along the road (a lane drop, merge-v0's
  acceleration lane: ``drivebet.lane_ends``) and a lane beside it goes on further, the command is that side
  (the side whose lane goes on further; left on a tie). Where the ego's lane goes on but a lane beside it ends
  within ``lane_end_m`` (merge-v0's acceleration lane beside the main road, the dropped lane the ego has just
  left), the command is ``RouteConfig.beside_end``: keep (default: a navigation system's "stay in the through
  lane"; a planner under free drifted onto merge-v0's ramp, off the road where it joins) or free. Otherwise
  free.
- in log replay (``eval replay``; a world that replays a log, ``LoggedWorld``) the route is the logged ego's
  own lane sequence: when the logged ego's lane changes over the next ``horizon_s`` s of its log sum to a net
  move left / right (``drivebet.road.lane_changes``, counted as the hindsight labels are; a change into an
  off-ramp's deceleration lane is one), the command is that side until the ego is in the lane the log moves
  to (the ego already that many lanes to that side of the logged ego now); otherwise free. A log that keeps
  its lane gives free, also where the ego has left the logged lane: the route says where to go, not where the
  log drove.

Where the route says nothing (free above), ``RouteConfig.otherwise`` decides: free (default, the planner chooses
its lane) or keep (a navigation that says "stay in lane" unless the route needs a change: the planner drives told
keep, e.g. ``data dagger --set route.otherwise=keep`` visits the states of a planner that brakes in its lane behind
a stopped car where under free it would pass). A run that reads only keep / left / right
(``encoder.command_free`` false) gets keep where the route says free, as it does without a route.

Drawn commands (``RouteConfig.draw_rate`` > 0, default 0: none): where the route says nothing, a navigation that
also asks for lane changes of its own - at a Poisson rate of ``draw_rate`` per s it draws a side that has a lane
beside the ego and commands it until the ego is a lane to that side of where it was told (or ``draw_hold_s`` s
have passed); a drawn command is never keep or free, and ``otherwise`` applies only where nothing is drawn.
``data dagger`` with drawn commands visits the states of a planner told left / right, beside a free lane or a
blocked one, and its labelling expert wishes the drawn side (eval/dagger.py). The draws are seeded by the
episode (``DrawnCommands``), so an episode repeats exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from data_tools.highway.env import SIM_DT
from drivebet.errors import ConfigError
from drivebet.lane_ends import lane_ends
from drivebet.model.config import COMMAND_NAMES, FREE_COMMAND
from drivebet.planner import planner_commands
from drivebet.road import RoadGeometry, lane_changes

KEEP, LEFT, RIGHT = (COMMAND_NAMES.index(c) for c in ("keep", "left", "right"))


@dataclass(frozen=True)
class RouteConfig:
    """Where a route gives a command: ``lane_end_m`` m ahead of a lane's end on a highway-env road; over the
    next ``horizon_s`` s of a replayed log (None: the plan's horizon, the window of the hindsight labels)."""

    lane_end_m: float = 150.0       # a 6 s plan at 25 m/s
    horizon_s: float | None = None
    beside_end: str = "keep"        # keep | free: the command where a lane beside the ego's ends within lane_end_m
    otherwise: str = "free"         # free | keep: the command where the route says nothing
    draw_rate: float = 0.0          # 1/s: drawn left / right commands where the route says nothing (0: none)
    draw_hold_s: float = 6.0        # s a drawn command lasts at most (it ends once the ego is in that lane)

    def __post_init__(self) -> None:
        if not self.lane_end_m > 0 or not (self.horizon_s is None or self.horizon_s > 0):
            raise ConfigError(f"route: lane_end_m ({self.lane_end_m}) and horizon_s ({self.horizon_s}) must be > 0")
        if not (np.isfinite(self.draw_rate) and self.draw_rate >= 0 and self.draw_hold_s > 0):
            raise ConfigError(f"route: draw_rate ({self.draw_rate}) must be >= 0 and draw_hold_s "
                              f"({self.draw_hold_s}) > 0")
        for key in ("beside_end", "otherwise"):
            if getattr(self, key) not in ("keep", "free"):
                raise ConfigError(f"route.{key}: {getattr(self, key)!r} is not keep or free")


@runtime_checkable
class LoggedWorld(Protocol):
    """A world that replays a log (``eval.replay.world.ReplayWorld``): the frame now, the last frame of the
    logged ego's track and its logged poses ahead."""

    geometry: RoadGeometry
    frame: int
    log_end: int

    def ego_state(self) -> np.ndarray: ...

    def logged_future(self, times: np.ndarray) -> np.ndarray: ...


def free_command(planner: Any, label: str) -> int:
    """The command id that lets ``planner`` decide (free; keep for a run of the 3 hindsight commands only);
    a ConfigError naming ``--planner label`` when the planner reads no left / right command."""
    commands = planner_commands(planner)
    if "left" not in commands or "right" not in commands:
        raise ConfigError(f"--planner {label}: +route hands the planner the route's commands, but it reads none "
                          f"(a run trained with encoder.use_command: true does)")
    return FREE_COMMAND if "free" in commands else KEEP


def _lane_ends_at(geometry: RoadGeometry, state: np.ndarray, reach: float) -> np.ndarray:
    """(3,) m to the end of the ego's, the left and the right lane at pose ``state`` (>= 3,: x, y, yaw), clipped
    to [0, ``reach``]; 0 where no lane lies beside (``drivebet.lane_ends``)."""
    xy = np.asarray(state[:2], dtype=np.float64)[None]
    lane = geometry.project(xy, np.asarray([state[2]], dtype=np.float64))
    return lane_ends(geometry, lane, xy, reach)[0]


def lanes_moved(geometry: RoadGeometry, before: np.ndarray, after: np.ndarray) -> int:
    """Net lane changes from pose ``before`` to pose ``after`` (>= 3,: x, y, yaw): > 0 left, < 0 right
    (``drivebet.road.lane_changes`` over the two poses)."""
    pair = np.stack([np.asarray(before[:3], dtype=np.float64), np.asarray(after[:3], dtype=np.float64)])
    return int(lane_changes(geometry, pair[:, None, :2], pair[:, None, 2], np.ones((2, 1), dtype=bool))[0, 0])


def lane_end_command(geometry: RoadGeometry, state: np.ndarray, cfg: RouteConfig) -> int:
    """LEFT / RIGHT when the ego's lane ends within ``cfg.lane_end_m`` m and the lane on that side goes on
    further; KEEP when ``cfg.beside_end`` is keep, the ego's lane goes on that far and a lane beside it ends
    within it; else FREE_COMMAND. ``state`` (>= 3,) the ego's world x, y, yaw."""
    reach = cfg.lane_end_m
    ego, left, right = _lane_ends_at(geometry, state, reach)
    if ego >= reach:                 # beside: 0 where no lane lies beside, reach where it goes on that far
        ends_beside = any(0.0 < side < reach for side in (left, right))
        return KEEP if cfg.beside_end == "keep" and ends_beside else FREE_COMMAND
    if max(left, right) <= ego:
        return FREE_COMMAND
    return LEFT if left >= right else RIGHT


def logged_route_command(geometry: RoadGeometry, logged: np.ndarray, ego: np.ndarray) -> int:
    """LEFT / RIGHT when the logged ego's poses ``logged`` (F, 3: world x, y, yaw, now first) change lanes to a
    net side and the ego (pose ``ego`` (>= 3,) now) is not yet that many lanes to that side of the logged ego
    now, else FREE_COMMAND."""
    logged = np.asarray(logged, dtype=np.float64)
    ones = np.ones((len(logged), 1), dtype=bool)
    net = int(lane_changes(geometry, logged[:, None, :2], logged[:, None, 2], ones).sum())
    if net == 0:
        return FREE_COMMAND
    beside = lanes_moved(geometry, logged[0], ego)             # lanes from the logged ego now to the ego now
    if (net - beside) * np.sign(net) <= 0:
        return FREE_COMMAND
    return LEFT if net > 0 else RIGHT


class SideHold:
    """A side (LEFT / RIGHT) told for a while: ``side`` (None: nothing held) until the ego is a lane to that side of
    the pose where the hold began or ``hold_s`` s have passed (``held``). Drawn commands and a planner's own lane
    changes (``LaneCommitment``) hold their sides this way."""

    def __init__(self, hold_s: float):
        self.hold_s = hold_s
        self.side: int | None = None
        self._until = 0.0
        self._from = np.zeros(3)                   # the ego's pose when the hold began

    def hold(self, side: int, now: float, pose: np.ndarray) -> None:
        """Hold ``side`` from world time ``now`` and ego pose ``pose`` (>= 3,: x, y, yaw) on."""
        self.side, self._until, self._from = side, now + self.hold_s, np.asarray(pose[:3], dtype=np.float64).copy()

    def held(self, world: Any) -> int | None:
        """The side still held now, or None (the hold over: the ego is there, or ``hold_s`` has passed)."""
        if self.side is not None:
            moved = lanes_moved(world.geometry, self._from, world.ego_state())
            there = moved > 0 if self.side == LEFT else moved < 0
            if float(world.time) > self._until or there:
                self.side = None
        return self.side


class DrawnCommands(SideHold):
    """One episode's drawn left / right commands (module docstring), seeded by the episode's ``seed``.
    ``side`` is the command drawn now (LEFT / RIGHT) or None."""

    STREAM = 0x64726177            # the draws' own random stream of the episode seed

    def __init__(self, cfg: RouteConfig, seed: int):
        super().__init__(cfg.draw_hold_s)
        self.rate, self.reach = cfg.draw_rate, cfg.lane_end_m
        self.rng = np.random.default_rng([int(seed), self.STREAM])
        self._last: float | None = None            # world time of the last call

    def __call__(self, world: Any) -> int:
        """The drawn command now: the one held (until the ego is a lane to its side of where it was told, or
        ``hold_s`` has passed), else a new one at the Poisson rate, else FREE_COMMAND."""
        now, state = float(world.time), world.ego_state()
        elapsed = 0.0 if self._last is None else max(now - self._last, 0.0)
        self._last = now
        if self.held(world) is not None:
            return self.side
        if self.rng.random() >= 1.0 - np.exp(-self.rate * elapsed):
            return FREE_COMMAND
        _, left, right = _lane_ends_at(world.geometry, state, self.reach)     # 0: no lane on that side
        sides = [side for side, length in ((LEFT, left), (RIGHT, right)) if length > 0]
        if not sides:
            return FREE_COMMAND
        self.hold(sides[int(self.rng.integers(len(sides)))], now, state)
        return self.side


class LaneCommitment(SideHold):
    """A free planner's own lane changes held (``planner.commit_s`` > 0): once a plan made under free changes
    lanes, the next replans are told that side until the hold is over (``SideHold``: the ego is a lane to that side
    of where that plan began, or ``hold_s`` s have passed), or a plan made under the told side keeps its lane (the
    planner refuses: the lane is blocked). A free planner that decides afresh at every replan can turn back
    half-way through a lane change and end behind the braking leader it was leaving."""

    @staticmethod
    def fits(commands: tuple[str, ...] | list[str]) -> bool:
        """Whether a planner reading ``commands`` (``planner_commands``) can hold its lane changes: it is told
        free to decide and left / right to hold."""
        return {"free", "left", "right"} <= set(commands)

    def command(self, world: Any, command: int) -> int:
        """The command to hand over now: the held side where ``command`` (the route's, as the run takes it) is
        free; any other command of the route ends the hold and is handed over as it is."""
        if command != FREE_COMMAND:
            self.side = None
        side = self.held(world)
        return command if side is None else side

    def planned(self, world: Any, plan: np.ndarray, pose: np.ndarray, told: int) -> None:
        """After a plan ``plan`` (T, >= 3: world x, y, yaw) made at ego pose ``pose`` under command ``told``:
        hold its side when it changes lanes under free; end the hold when a plan under the held side does not
        change lanes to it."""
        moved = lanes_moved(world.geometry, pose, plan[-1])
        side = LEFT if moved > 0 else RIGHT if moved < 0 else None
        if self.side is not None and told == self.side:
            if side != self.side:
                self.side = None
        elif told == FREE_COMMAND and side is not None:
            self.hold(side, float(world.time), pose)


def route_command(world: Any, cfg: RouteConfig, plan_horizon_s: float, draws: DrawnCommands | None = None) -> int:
    """The route's command id now (module docstring): from the log of a ``LoggedWorld`` over ``cfg.horizon_s``
    (None: ``plan_horizon_s``) s, else from the lane graph of the world's road; where that is free, the one
    ``draws`` draws (if any), and where nothing is drawn ``cfg.otherwise``'s."""
    state = world.ego_state()
    if not isinstance(world, LoggedWorld):
        command = lane_end_command(world.geometry, state, cfg)
    else:
        horizon = plan_horizon_s if cfg.horizon_s is None else cfg.horizon_s
        frames = min(round(horizon / SIM_DT), world.log_end - world.frame)  # the log's own frames, not extrapolated
        command = logged_route_command(world.geometry, world.logged_future(np.arange(frames + 1) * SIM_DT), state)
    if command == FREE_COMMAND and draws is not None:
        command = draws(world)
    elif draws is not None:
        draws.side = None            # the route's own command ends a drawn one
    return KEEP if command == FREE_COMMAND and cfg.otherwise == "keep" else command
