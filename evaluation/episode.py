"""One evaluation episode in-process: the world's step function and one controller per robot, lockstep.

No transport, but the same data path as `nmpc-lbf run`: each observation is built as the world
server's LaserScan and Odometry, serialized to CDR and decoded by the agent's own conversions
(robot_agent.ros_messages), so a controller sees exactly the bytes an agent process would (float32
angles and ranges, quaternion yaw), and the command goes back through the agent's `safe_command`.
With one BLAS thread (nmpc_lbf.process_tuning.single_threaded, as every agent runs) an in-process
episode and the same scenario through the real launcher agree (tests check 1e-6 m).

Per step: observe -> every live robot's inputs filed as the node files them (its odometries and,
when one is due, its scan, paired by robot_agent.pairing) -> controller.step on the newest scan
and odometry at the tick -> learn (after the command, as the node does) -> world.step. Under a
realism profile the scan comes every few ticks and the odometry at its own rate, as over Zenoh.
The episode ends when the world does (every robot reached or collided, or the scenario's duration),
or, if asked (`stall_s`), early when every unfinished robot has stood still
that long in a static scene (reported as a timeout, ended "stalled").

This is the one in-process loop: the suite, the tests, the tuning script and the collision
diagnostics all run it, adding what they need through EpisodeHooks rather than a copy of the loop.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from evaluation.outcomes import COLLIDED, SUCCESS, TIMEOUT
from nmpc_lbf.process_tuning import freeze_heap
from nmpc_lbf.wire.codec import decode, encode, header, seconds_from_key, stamp_key
from robot_agent.pairing import ObservationPairer
from robot_agent.ros_messages import pose_from_odom, safe_command, scan_from_msg
from world_server import messages
from world_server.scenario import agent_realism
from world_server.scenario_types import Scenario
from world_server.sim import COLLISION, GOAL_REACHED, World


@dataclass(frozen=True)
class EpisodeSettings:
    """How an episode is run and judged (not how the robots are controlled)."""

    stall_s: float = 0.0
    """End early when every unfinished robot moved less than stall_distance_m over this many s of
    simulation time in a scene without moving obstacles (0: never, the default). Off by default
    because a robot that stood still can go on (its barrier keeps learning, its back-up recovery
    fires): 20 s cut a 3-robot crossing at 34.3 s that `nmpc-lbf run` finished at 47.55 s."""
    stall_distance_m: float = 0.05
    """Displacement below which a robot counts as standing still."""
    deadlock_window_s: float = 10.0
    """A robot neither at its goal nor collided at the end is deadlocked if it moved less than
    stall_distance_m over the last this many seconds."""


class EpisodeHooks:
    """What a caller adds to the episode loop; the defaults do nothing.

    `robot_step` sees each controlled robot's step after its controller answered and before it
    learns (so the barrier it solved with is still in place); `world_step` sees every step's
    commands and events once the world has moved, and ends the episode by returning True."""

    def robot_step(self, world: World, name: str, scan, pose, controller, result) -> None:
        pass

    def world_step(self, world: World, commands: dict, events: list) -> bool:
        return False


@dataclass
class RobotTrack:
    """What one robot did during an episode."""

    start: np.ndarray
    goal: np.ndarray
    poses: list = field(default_factory=list)  # (x, y, theta) at every step, the start first
    reached_t: float | None = None
    collisions: int = 0
    min_clearance_obstacle: float = math.inf
    min_clearance_robot: float = math.inf
    step_ms: list = field(default_factory=list)
    compute_ms: list = field(default_factory=list)
    solve_ms: list = field(default_factory=list)  # the navigating steps' solves
    fallbacks: int = 0
    solver_failures: int = 0
    max_slack: float = 0.0
    monitor_interventions: int = 0  # commands the safety monitor slowed or stopped
    started_moving_s: float | None = None  # the first step commanding |v| > 1 mm/s

    @property
    def reached(self) -> bool:
        return self.reached_t is not None

    @property
    def collided(self) -> bool:
        return self.collisions > 0

    def final_error(self) -> float:
        """Distance of the last axle position from the goal, m."""
        return math.dist(self.poses[-1][:2], self.goal)

    def path_length(self) -> float:
        p = np.asarray(self.poses)[:, :2]
        return float(np.sum(np.hypot(*np.diff(p, axis=0).T))) if len(p) > 1 else 0.0

    def moved_over(self, steps: int) -> float:
        if len(self.poses) <= steps:
            return math.inf
        return math.dist(self.poses[-1][:2], self.poses[-1 - steps][:2])


@dataclass
class EpisodeRun:
    """The outcome of one episode: the result row's metrics and every robot's trajectory."""

    metrics: dict
    tracks: dict[str, RobotTrack]

    @property
    def success(self) -> bool:
        return self.metrics["outcome"] == SUCCESS

    def trajectories(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(track.poses) for name, track in self.tracks.items()}

    def table(self) -> str:
        """A line for the episode and one per robot, for a person reading a test failure or a tuning run."""
        m = self.metrics
        lines = [f"{m['outcome']} ({m['ended']}) sim={m['sim_time_s']:.2f}s wall={m['wall_s']:.1f}s"]
        for name, r in self.tracks.items():
            solve = np.percentile(r.solve_ms, [50, 95]) if r.solve_ms else (0.0, 0.0)
            robot = f"{r.min_clearance_robot:.3f}" if math.isfinite(r.min_clearance_robot) else "-"
            lines.append(
                f"{name}: reached={r.reached} collided={r.collided} t_goal={r.reached_t} err={r.final_error():.3f} "
                f"clr_obs={r.min_clearance_obstacle:.3f} clr_rob={robot} fallbacks={r.fallbacks} "
                f"failures={r.solver_failures} monitor={r.monitor_interventions} max_slack={r.max_slack:.2e} "
                f"start={r.started_moving_s} "
                f"solve p50/p95={solve[0]:.1f}/{solve[1]:.1f} ms"
            )
        return "\n".join(lines)


def wire_observation(robot: str, observation, scenario: Scenario, scan_time: float | None = None):
    """(Scan or None, [Pose, ...]) exactly as an agent decodes them from the world server's
    messages: the step's scan (None when none is due) and its odometries, oldest first."""
    scan = None
    if observation.ranges is not None:
        scan_msg = messages.laser_scan(robot, observation, scenario.lidar, scan_time or scenario.world.dt)
        scan = scan_from_msg(decode(encode(scan_msg, messages.LASER_SCAN), messages.LASER_SCAN))
    poses = [
        pose_from_odom(decode(encode(messages.odometry(robot, sample, "odom"), messages.ODOMETRY), messages.ODOMETRY))
        for sample in observation.odometry
    ]
    return scan, poses


def file_observation(pairer: ObservationPairer, robot: str, observation, world: World) -> None:
    """File one step's odometries, then its scan, in the pairer as the node's callbacks do (the
    world server publishes them in that order, and Zenoh keeps it)."""
    scan, poses = wire_observation(robot, observation, world.scenario, world.scan_period)
    for pose in poses:
        pairer.add_odom(_key(pose.stamp), pose)
    if scan is not None:
        pairer.add_scan(_key(scan.stamp), scan)


def _key(t: float) -> int:
    return stamp_key(header(t).stamp)


def controller_overrides(scenario: Scenario) -> dict:
    """The scenario's [agent] table with dt set to the world's, as the launcher passes it."""
    overrides = dict(scenario.agent)
    overrides.setdefault("dt", scenario.world.dt)
    return {**agent_realism(scenario), **overrides}  # the scenario's [agent] table wins


def parse_method(spec: str) -> tuple[str, dict[str, str]]:
    """A method spec "NAME" or "NAME:key=value:key=value" (a variant: settings over the method's,
    so two configurations run side by side in one sweep) -> (NAME, {key: value})."""
    name, *pairs = spec.split(":")
    overrides = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"method {spec!r}: expected NAME:key=value[:key=value...], got {pair!r}")
        overrides[key.strip()] = value.strip()
    return name.strip(), overrides


#: Set by a sweep's SIGTERM/SIGINT handler (evaluation.cli). The KeyboardInterrupt the handler
#: raises is swallowed when it lands inside an IPOPT solve (CasADi turns it into a failed solve),
#: so the episode loop also stops on this flag, at its next step.
INTERRUPTED = threading.Event()


def run_episode(
    scenario: Scenario,
    method: str,
    settings: EpisodeSettings = EpisodeSettings(),
    hooks: EpisodeHooks | None = None,
    overrides: dict | None = None,
    until: float | None = None,
) -> EpisodeRun:
    """Run `scenario` with every robot driven by `method` (a spec, see parse_method; `overrides`
    go on top of its settings) until the world finishes, stalls, reaches `until` s of simulation
    time, or a hook ends it."""
    from robot_agent.methods import build_controller

    world = World(scenario)
    hooks = hooks or EpisodeHooks()
    method, variant = parse_method(method)
    overrides = {**controller_overrides(scenario), **variant, **(overrides or {})}
    controllers = {spec.name: build_controller(method, overrides, spec.goal) for spec in scenario.robots}
    pairers = {name: ObservationPairer() for name in controllers}  # the node's defaults
    freeze_heap()
    tracks = {
        spec.name: RobotTrack(np.array(spec.start, float), np.array(spec.goal[:2], float), [tuple(spec.start)])
        for spec in scenario.robots
    }
    stall_steps = int(round(settings.stall_s / world.dt)) if settings.stall_s > 0 else 0
    stalled = False
    incidents: set = set()  # collisions, a robot-robot contact once although both robots report it
    wall0 = time.perf_counter()
    try:
        while not world.finished and (until is None or world.t < until - 1e-9):
            if INTERRUPTED.is_set():
                raise KeyboardInterrupt
            commands = _control_step(world, controllers, pairers, tracks, hooks)
            events = world.step(commands)
            _record_step(world, events, tracks, incidents)
            if hooks.world_step(world, commands, events):
                break
            if stall_steps and not world.scene.has_moving and _stalled(world, tracks, stall_steps, settings):
                stalled = True
                break
    finally:
        for controller in controllers.values():
            controller.close()
    metrics = episode_metrics(world, tracks, settings, time.perf_counter() - wall0, stalled, len(incidents))
    return EpisodeRun(metrics, tracks)


def _control_step(world: World, controllers: dict, pairers: dict, tracks: dict, hooks: EpisodeHooks) -> dict:
    observations = world.observe()
    t = seconds_from_key(_key(world.t))  # the tick as the node reads it from `clock`
    commands = {}
    for name, controller in controllers.items():
        if world.has_collided(name):
            continue
        file_observation(pairers[name], name, observations[name], world)
        scan, scan_pose, _, pose = pairers[name].newest()
        t0 = time.perf_counter()
        result = controller.step(scan, pose, scan_pose=scan_pose, t=t)
        commands[name] = safe_command(result.command)
        t_hook = time.perf_counter()
        hooks.robot_step(world, name, scan, pose, controller, result)
        hook_s = time.perf_counter() - t_hook  # the caller's, not the controller's
        controller.learn()
        track = tracks[name]
        track.compute_ms.append(1000 * (time.perf_counter() - t0 - hook_s))
        _record_diagnostics(track, result, world.t)
    return commands


def _record_diagnostics(track: RobotTrack, result, t: float) -> None:
    d = result.diagnostics
    track.step_ms.append(d.step_ms)
    if d.phase == "navigating":
        track.solve_ms.append(d.solve_ms)
    track.fallbacks = d.fallbacks_total
    track.solver_failures = d.solver_failures_total
    track.max_slack = max(track.max_slack, d.max_slack)
    track.monitor_interventions = d.monitor_interventions_total
    if track.started_moving_s is None and abs(result.command[0]) > 1e-3:
        track.started_moving_s = t


def _record_step(world: World, events: list, tracks: dict, incidents: set) -> None:
    for name, clearance in world.clearances().items():
        track = tracks[name]
        track.poses.append(world.pose(name))
        track.min_clearance_obstacle = min(track.min_clearance_obstacle, clearance.obstacle)
        if clearance.robot is not None:
            track.min_clearance_robot = min(track.min_clearance_robot, clearance.robot)
    for event in events:
        if event.kind == GOAL_REACHED:
            tracks[event.robot].reached_t = round(event.t, 3)
        elif event.kind == COLLISION:
            tracks[event.robot].collisions += 1
            party = frozenset((event.robot, event.other)) if event.other in tracks else (event.robot, event.other)
            incidents.add((round(event.t, 6), party))


def _stalled(world: World, tracks: dict, steps: int, settings: EpisodeSettings) -> bool:
    moving = [n for n in tracks if not (world.has_reached(n) or world.has_collided(n))]
    return bool(moving) and all(tracks[n].moved_over(steps) < settings.stall_distance_m for n in moving)


def _percentile(values: list, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def _finite_or_none(value: float, digits: int = 4) -> float | None:
    return round(float(value), digits) if math.isfinite(value) else None


def episode_metrics(
    world: World, tracks: dict, settings: EpisodeSettings, wall_s: float, stalled: bool, collisions: int
) -> dict:
    """The result row's metrics (docs/outputs.md) from the robots' tracks; `collisions` counts incidents."""
    names = list(tracks)
    reached = [n for n in names if tracks[n].reached_t is not None and not world.has_collided(n)]
    if collisions:
        outcome = COLLIDED
    elif len(reached) == len(names):
        outcome = SUCCESS
    else:
        outcome = TIMEOUT
    window = int(round(settings.deadlock_window_s / world.dt))
    deadlocked = [
        n
        for n in names
        if n not in reached and not world.has_collided(n) and tracks[n].moved_over(window) < settings.stall_distance_m
    ]
    times = [tracks[n].reached_t for n in reached]
    ratios = [
        tracks[n].path_length() / max(float(np.hypot(*(tracks[n].goal - tracks[n].start[:2]))), 1e-6) for n in reached
    ]
    step_ms = [v for t in tracks.values() for v in t.step_ms]
    compute_ms = [v for t in tracks.values() for v in t.compute_ms]
    robot_clearance = min((t.min_clearance_robot for t in tracks.values()), default=math.inf)
    return {
        "outcome": outcome,
        "robots": len(names),
        "reached": len(reached),
        "collisions": collisions,
        "makespan_s": max(times) if outcome == SUCCESS else None,
        "mean_time_to_goal_s": round(float(np.mean(times)), 3) if times else None,
        "path_length_ratio": round(float(np.mean(ratios)), 4) if ratios else None,
        "min_clearance_obstacle_m": _finite_or_none(min(t.min_clearance_obstacle for t in tracks.values())),
        "min_clearance_robot_m": _finite_or_none(robot_clearance),
        "deadlocked_robots": len(deadlocked),
        "step_ms_p95": _percentile(step_ms, 95),
        "compute_ms_p50": _percentile(compute_ms, 50),
        "compute_ms_p95": _percentile(compute_ms, 95),
        "solver_failures": sum(t.solver_failures for t in tracks.values()),
        "fallbacks": sum(t.fallbacks for t in tracks.values()),
        "monitor_interventions": sum(t.monitor_interventions for t in tracks.values()),
        "robot_minutes": round(len(names) * world.t / 60.0, 4),
        "sim_time_s": round(world.t, 3),
        "ended": "stalled" if stalled else (world.finish_reason or "stopped"),
        "wall_s": round(wall_s, 3),
    }
