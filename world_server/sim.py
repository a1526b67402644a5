"""The transport-free world: `World(scenario)`, `observe()` and `step(commands)`.

Usage (what the world server and the controller's tuning loop both do):

    world = World(load_scenario("deploy/scenarios/swap8.toml"))
    while not world.finished:
        observations = world.observe()              # {name: Observation} at time world.t
        events = world.step({name: (v, w), ...})    # advances one dt with the commands held

Time: step k observes the state at t = k * dt; step() moves to k + 1. A robot missing from
`commands`, or a non-finite command, gets (0, 0). Commands are clipped to the TurtleBot3 Burger
limits. A collided robot is stopped for good and ignores commands. The run finishes when every
robot has reached its goal ("all_reached"), when every robot has either reached or collided
with at least one collision ("collided"), or when `duration` of simulation time has passed
("timeout"); after that step() does nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from world_server.geometry import Scene
from world_server.kinematics import clip_commands, unicycle_step
from world_server.raycast import cast_rays
from world_server.scenario import ROBOT_RADIUS, Scenario

COLLISION = "collision"
GOAL_REACHED = "goal_reached"
RUN_FINISHED = "run_finished"


@dataclass(frozen=True)
class Observation:
    """What one robot's sensors report at simulation time `stamp`."""

    stamp: float  # s, step * dt
    ranges: np.ndarray  # float32 (rays,), beam k at k * 2 pi / rays from the heading; +inf none, -inf too close
    pose: tuple[float, float, float]  # x y theta of the axle centre (perfect odometry)
    twist: tuple[float, float]  # v w being applied


@dataclass(frozen=True)
class Event:
    kind: str  # "collision", "goal_reached", "run_finished"
    robot: str = ""
    other: str = ""  # collision: "obstacle:<index>", "wall" or a robot name
    x: float = 0.0
    y: float = 0.0
    detail: str = ""  # run_finished: "all_reached", "collided" or "timeout"
    t: float = 0.0  # simulation time it happened at


@dataclass(frozen=True)
class Clearance:
    """Distances between true surfaces, m (negative = overlap)."""

    obstacle: float  # to the nearest obstacle or wall
    robot: float | None  # to the nearest other robot; None when alone


class World:
    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.scene = Scene(scenario)
        self.names = [r.name for r in scenario.robots]
        self.index = {name: i for i, name in enumerate(self.names)}
        self.dt = scenario.world.dt
        self.goal_tolerance = scenario.goal_tolerance
        self.poses = np.array([r.start for r in scenario.robots], float)
        self.goals = np.array([r.goal[:2] for r in scenario.robots], float)
        self.twists = np.zeros((len(self.names), 2))
        self.collided = np.zeros(len(self.names), bool)
        self.reached = np.zeros(len(self.names), bool)
        self.step_index = 0
        self.finished = False
        self.finish_reason = ""
        self._observed: tuple[int, dict[str, Observation]] | None = None

    @property
    def t(self) -> float:
        return self.step_index * self.dt

    def time_of(self, step_index: int) -> float:
        return step_index * self.dt

    # -- sensing ----------------------------------------------------------------------------
    def observe(self) -> dict[str, Observation]:
        """Every robot's scan, pose and twist at the current step (cached per step)."""
        if self._observed is not None and self._observed[0] == self.step_index:
            return self._observed[1]
        ranges = self.scan_ranges()
        t = self.t
        observations = {
            name: Observation(
                stamp=t,
                ranges=ranges[i],
                pose=(float(self.poses[i, 0]), float(self.poses[i, 1]), float(self.poses[i, 2])),
                twist=(float(self.twists[i, 0]), float(self.twists[i, 1])),
            )
            for i, name in enumerate(self.names)
        }
        self._observed = (self.step_index, observations)
        return observations

    def scan_ranges(self) -> np.ndarray:
        """(N, rays) float32 LiDAR ranges of every robot, with noise and REP-117 limits applied."""
        lidar = self.scenario.lidar
        shapes = self.scene.shapes(self.t)
        n_obstacle_circles = len(shapes.circles)
        bodies = np.column_stack([self.poses[:, :2], np.full(len(self.names), ROBOT_RADIUS)])
        circles = np.vstack([shapes.circles, bodies])
        own = n_obstacle_circles + np.arange(len(self.names))
        ranges = cast_rays(
            self.poses[:, :2], self.poses[:, 2], lidar.rays, lidar.range_max, circles, shapes.edges, exclude_circle=own
        )
        if lidar.noise_std > 0:
            rng = np.random.default_rng([self.scenario.world.seed, self.step_index])
            ranges = ranges + rng.normal(0.0, lidar.noise_std, ranges.shape)  # inf stays inf
            ranges[ranges > lidar.range_max] = np.inf
        ranges[ranges < lidar.range_min] = -np.inf
        ranges = ranges.astype(np.float32)
        ranges.flags.writeable = False  # observations are cached and shared: nobody may edit them
        return ranges

    # -- stepping -------------------------------------------------------------------------
    def step(self, commands: dict[str, tuple[float, float]] | None = None) -> list[Event]:
        """Advance one dt with each robot's (v, w) held; returns what happened at the new time."""
        if self.finished:
            return []
        n = len(self.names)
        v, w = np.zeros(n), np.zeros(n)
        for name, (cv, cw) in (commands or {}).items():
            if name in self.index:
                v[self.index[name]], w[self.index[name]] = cv, cw
        v, w = clip_commands(v, w)
        v[self.collided] = 0.0
        w[self.collided] = 0.0
        self.poses = unicycle_step(self.poses, v, w, self.dt)
        self.twists = np.column_stack([v, w])
        self.step_index += 1
        events = self._collisions() + self._goals()
        events += self._finish()
        return events

    def _collisions(self) -> list[Event]:
        t = self.t
        events = []
        obstacle_distance = self.scene.signed_distances(self.poses[:, :2], t) - ROBOT_RADIUS
        robot_distance = self._robot_distances()
        newly = []
        for i, name in enumerate(self.names):
            if self.collided[i]:
                continue
            k = int(np.argmin(obstacle_distance[i])) if obstacle_distance.shape[1] else -1
            j = int(np.argmin(robot_distance[i])) if len(self.names) > 1 else -1
            if k >= 0 and obstacle_distance[i, k] < 0:
                other = self.scene.labels[k]
            elif j >= 0 and robot_distance[i, j] < 0:
                other = self.names[j]
            else:
                continue
            newly.append(i)
            events.append(Event(COLLISION, name, other, float(self.poses[i, 0]), float(self.poses[i, 1]), t=t))
        for i in newly:
            self.collided[i] = True
            self.twists[i] = 0.0
        return events

    def _goals(self) -> list[Event]:
        t = self.t
        distance = np.hypot(*(self.poses[:, :2] - self.goals).T)
        events = []
        for i in np.flatnonzero((distance <= self.goal_tolerance) & ~self.reached & ~self.collided):
            self.reached[i] = True
            events.append(
                Event(
                    GOAL_REACHED,
                    self.names[i],
                    "",
                    float(self.poses[i, 0]),
                    float(self.poses[i, 1]),
                    f"error {distance[i]:.3f} m",
                    t=t,
                )
            )
        return events

    def _finish(self) -> list[Event]:
        if self.reached.all():
            reason = "all_reached"
        elif (self.reached | self.collided).all():
            reason = "collided"
        elif self.t >= self.scenario.world.duration - 1e-9:
            reason = "timeout"
        else:
            return []
        return [self.finish(reason)]

    def finish(self, reason: str) -> Event:
        """End the run now (the server calls this with "stopped" on a signal)."""
        self.finished = True
        self.finish_reason = reason
        return Event(RUN_FINISHED, detail=reason, t=self.t)

    # -- ground truth ---------------------------------------------------------------------
    def _robot_distances(self) -> np.ndarray:
        p = self.poses[:, :2]
        d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1]) - 2 * ROBOT_RADIUS
        np.fill_diagonal(d, np.inf)
        return d

    def clearances(self) -> dict[str, Clearance]:
        """Per robot: min distance from its true surface to any obstacle (or wall), to any other robot."""
        obstacle = (self.scene.signed_distances(self.poses[:, :2], self.t) - ROBOT_RADIUS).min(axis=1, initial=math.inf)
        robot = self._robot_distances().min(axis=1) if len(self.names) > 1 else [None] * len(self.names)
        return {
            name: Clearance(float(obstacle[i]), None if robot[i] is None else float(robot[i]))
            for i, name in enumerate(self.names)
        }

    def has_reached(self, name: str) -> bool:
        return bool(self.reached[self.index[name]])

    def has_collided(self, name: str) -> bool:
        return bool(self.collided[self.index[name]])

    def pose(self, name: str) -> tuple[float, float, float]:
        x, y, th = self.poses[self.index[name]]
        return float(x), float(y), float(th)
