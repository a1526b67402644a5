"""In-process closed loop for tests and tuning: one World and one Controller per robot in lockstep.

No Zenoh: each step every controller gets its robot's observation, and the world advances with
all commands. Test code may import world_server; the robot_agent package never does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot_agent.controller import StepResult
from robot_agent.methods import DEFAULT_METHOD, build_controller
from robot_agent.observation import Pose, Scan
from world_server.scenario import load_scenario
from world_server.sim import World


@dataclass
class RobotOutcome:
    reached: bool = False
    collided: bool = False
    time_to_goal_s: float | None = None
    final_error_m: float = math.inf
    min_clearance_obstacle_m: float = math.inf
    min_clearance_robot_m: float | None = None
    fallbacks: int = 0
    solver_failures: int = 0
    max_slack: float = 0.0
    solve_ms: list[float] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    started_moving_s: float | None = None


@dataclass
class Outcome:
    robots: dict[str, RobotOutcome]
    sim_time_s: float
    wall_time_s: float
    finish_reason: str
    events: list

    @property
    def success(self) -> bool:
        return all(r.reached and not r.collided for r in self.robots.values())

    def table(self) -> str:
        lines = [f"finish={self.finish_reason} sim={self.sim_time_s:.1f}s wall={self.wall_time_s:.1f}s"]
        for name, r in self.robots.items():
            solve = np.percentile(r.solve_ms, [50, 95]) if r.solve_ms else [0, 0]
            step = np.percentile(r.step_ms, [50, 95]) if r.step_ms else [0, 0]
            robot = "-" if r.min_clearance_robot_m is None else f"{r.min_clearance_robot_m:.3f}"
            lines.append(
                f"{name}: reached={r.reached} collided={r.collided} t_goal={r.time_to_goal_s} "
                f"err={r.final_error_m:.3f} clr_obs={r.min_clearance_obstacle_m:.3f} clr_rob={robot} "
                f"fallbacks={r.fallbacks} failures={r.solver_failures} max_slack={r.max_slack:.2e} "
                f"start={r.started_moving_s} solve p50/p95={solve[0]:.1f}/{solve[1]:.1f} "
                f"step p50/p95={step[0]:.1f}/{step[1]:.1f} ms"
            )
        return "\n".join(lines)


def scan_of(observation, lidar) -> Scan:
    rays = len(observation.ranges)
    return Scan(
        ranges=np.asarray(observation.ranges),
        angle_min=0.0,
        angle_increment=2 * math.pi / rays,
        range_min=lidar.range_min,
        range_max=lidar.range_max,
        stamp=observation.stamp,
    )


def pose_of(observation) -> Pose:
    x, y, theta = observation.pose
    return Pose(x, y, theta, observation.stamp)


def run_closed_loop(
    scenario_path: str | Path,
    overrides: dict | None = None,
    max_time_s: float | None = None,
    stop_on_collision: bool = True,
    on_step=None,
    method: str = DEFAULT_METHOD,
) -> Outcome:
    """Run a scenario to its end (all reached, collision, timeout or max_time_s) with one of
    robot_agent.methods.METHODS, the scenario's [agent] table and `overrides` on top of it."""
    scenario = load_scenario(scenario_path)
    agent = {**scenario.agent, **(overrides or {})}
    world = World(scenario)
    controllers = {spec.name: build_controller(method, agent, spec.goal) for spec in scenario.robots}
    outcomes = {name: RobotOutcome() for name in controllers}
    events = []
    limit = min(scenario.world.duration, max_time_s or math.inf)
    wall0 = time.perf_counter()
    try:
        while not world.finished and world.t < limit - 1e-9:
            observations = world.observe()
            commands = {}
            for name, controller in controllers.items():
                if world.has_collided(name):
                    continue
                result: StepResult = controller.step(
                    scan_of(observations[name], scenario.lidar), pose_of(observations[name])
                )
                commands[name] = result.command
                d = result.diagnostics
                out = outcomes[name]
                if d.phase == "navigating":
                    out.solve_ms.append(d.solve_ms)
                out.step_ms.append(d.step_ms)
                out.fallbacks = d.fallbacks_total
                out.solver_failures = d.solver_failures_total
                out.max_slack = max(out.max_slack, d.max_slack)
                if out.started_moving_s is None and abs(result.command[0]) > 1e-3:
                    out.started_moving_s = world.t
                controller.learn()
                if on_step is not None:
                    on_step(world, name, result)
            new_events = world.step(commands)
            events += new_events
            for name, clearance in world.clearances().items():
                out = outcomes[name]
                out.min_clearance_obstacle_m = min(out.min_clearance_obstacle_m, clearance.obstacle)
                if clearance.robot is not None:
                    out.min_clearance_robot_m = min(out.min_clearance_robot_m or math.inf, clearance.robot)
            for event in new_events:
                if event.kind == "goal_reached":
                    outcomes[event.robot].reached = True
                    outcomes[event.robot].time_to_goal_s = round(event.t, 3)
                elif event.kind == "collision":
                    outcomes[event.robot].collided = True
            if stop_on_collision and any(o.collided for o in outcomes.values()):
                break
    finally:
        for controller in controllers.values():
            controller.close()
    for name, spec in zip(controllers, scenario.robots):
        x, y, _ = world.pose(name)
        outcomes[name].final_error_m = math.hypot(x - spec.goal[0], y - spec.goal[1])
    return Outcome(outcomes, world.t, time.perf_counter() - wall0, world.finish_reason or "stopped", events)
