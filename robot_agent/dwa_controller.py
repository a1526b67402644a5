"""The dwa method behind robot_agent.controller_protocol.ControllerProtocol: robot_agent.dwa's choice
of (v, w) every step, the goal and phases as the NMPC controller's, no barrier and nothing to learn.

Diagnostics fill the NMPC's fields: solve_ms is the DWA's compute time, solver_success true,
solver_status "<admissible>/<sampled> admissible", min_predicted_h the chosen rollout's least
distance to a return minus (radius + margin) (>= 0 when admissible from a clear start).
The plan is the chosen rollout at the control period for sim_time.

It is apart from robot_agent.dwa because it takes the whole ControllerSettings (the NMPC's dt and
e_ref, reached_radius), and robot_agent.settings imports robot_agent.dwa for DwaSettings.
"""

from __future__ import annotations

import math
import time

import numpy as np

from robot_agent.dwa import choose, unicycle_arcs
from robot_agent.goal_latch import PHASE_NAVIGATING, GoalLatch
from robot_agent.observation import Pose, Scan, checked_goal, sensor_pose
from robot_agent.safety_monitor import SafetyMonitor
from robot_agent.scan_barrier import scan_returns
from robot_agent.settings import ControllerSettings
from robot_agent.step_result import Diagnostics, StepResult, check_finite_pose, monitored


class DwaController:
    """The dwa method behind ControllerProtocol (robot_agent.methods). No barrier, nothing to
    learn: it moves from the first scan."""

    def __init__(self, settings: ControllerSettings | None = None, goal: tuple[float, ...] | None = None):
        self.settings = settings or ControllerSettings()
        self.goal: tuple[float, ...] | None = None
        self._goal_latch = GoalLatch(self.settings.reached_radius, self.settings.nmpc.e_ref)
        self._step = 0
        self._twist = (0.0, 0.0)
        self.fallbacks = 0
        self.monitor = SafetyMonitor(
            self.settings.monitor,
            self.settings.nmpc.dt,
            command_latency=self.settings.command_latency,
            objects=None,  # every return closes head-on: with pillars closing from anywhere DWA,
            # which does not know of it, deadlocked beside one in scenario1_static (2.11 m short for good)
        )
        if goal is not None:
            self.set_goal(goal)

    def set_goal(self, goal: tuple[float, ...] | None) -> None:
        """(x, y) or (x, y, theta) in the odometry frame (the heading is not used); None stops."""
        goal = checked_goal(goal)
        if goal != self.goal:
            self.goal = goal
            self._goal_latch.reached = False

    def barrier_snapshot(self) -> None:
        """No learned barrier: None (the agent then publishes no nmpc/barrier)."""
        return None

    def barrier_in_use(self, scan: Scan, scan_pose: Pose) -> None:
        """No barrier: None."""
        return None

    def learn(self) -> None:
        """Nothing to learn."""

    def close(self) -> None:
        """Nothing to release."""

    def step(self, scan: Scan, pose: Pose, scan_pose: Pose | None = None, t: float | None = None) -> StepResult:
        """One control step: the DWA's command for the newest scan (taken at `scan_pose`, default
        `pose`) from the newest odometry `pose`; `t` is not needed (the window has no memory)."""
        t_start = time.perf_counter()
        check_finite_pose(pose)
        scan_pose = sensor_pose(scan_pose or pose, self.settings.lidar_offset)
        s, dt = self.settings.dwa, self.settings.nmpc.dt
        goal_distance = math.hypot(pose.x - self.goal[0], pose.y - self.goal[1]) if self.goal else 0.0
        phase = self._goal_latch.phase(self.goal is not None, goal_distance)
        choice = None
        solve_ms = 0.0
        if phase == PHASE_NAVIGATING:
            t0 = time.perf_counter()
            returns, _ = scan_returns(scan, scan_pose)
            choice = choose(s, (pose.x, pose.y, pose.theta), self._twist, self.goal[:2], returns, dt)
            solve_ms = 1000 * (time.perf_counter() - t0)
            command = choice.command
            if choice.fallback:
                self.fallbacks += 1
        else:
            command = (0.0, 0.0)
        v, w = (float(c) if math.isfinite(c) else 0.0 for c in command)
        n_plan = max(1, math.ceil(s.dwa_sim_time / dt - 1e-9))
        arcs = unicycle_arcs(np.array([v]), np.array([w]), pose.theta, dt * np.arange(n_plan + 1))[0]
        plan = arcs + np.array([pose.x, pose.y, 0.0])
        margin = s.dwa_robot_radius + s.dwa_safety_margin
        min_h = choice.min_clearance - margin if choice is not None and math.isfinite(choice.min_clearance) else 0.0
        diagnostics = Diagnostics(  # no barrier, no slack, no solver to fail: those stay at their defaults
            step=self._step,
            phase=phase,
            solve_ms=solve_ms,
            step_ms=1000 * (time.perf_counter() - t_start),
            solver_status=f"{choice.admissible}/{choice.sampled} admissible" if choice else "",
            solver_success=choice is not None,
            solver_iterations=1 if choice else 0,
            min_predicted_h=float(min_h),
            fallback=choice.fallback if choice else "",
            fallbacks_total=self.fallbacks,
            goal_distance_m=goal_distance,
        )
        self._step += 1
        result = StepResult(command=(v, w), plan=plan, diagnostics=diagnostics)
        result = monitored(result, self.monitor, scan, scan_pose, pose, t)
        self._twist = result.command  # the window is around what the base was told
        return result
