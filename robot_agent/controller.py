"""One robot's NMPC-LBF controller as a plain object: scan + pose in, command + plan + diagnostics out.

One step (the paper's Algorithm 1, one loop iteration):
    scan, pose -> barrier source (robot_agent.barrier_source: learned, scan or none) -> barrier
               -> perception (robot_agent.tracker, robot_agent.local_planner) -> tracks, subgoal
               -> reference (robot_agent.reference) -> Nmpc.solve with the barrier condition -> command
               -> safety monitor on the raw scan (robot_agent.safety_monitor) -> command
`step` solves with the barrier of the previous scan, and `learn` (run by the caller after the
command is out) trains on this one, so the control latency is the solve alone and the barrier is
Ts old; `train_before_solve` gives the paper's order (learn, then solve).

Decisions the paper leaves open:
- Start-up: the robot is held still (phase "learning") until the learner says its barrier is
  trustworthy; a barrier older than one scan period plus Ts (2 Ts when a scan comes every Ts) is
  not used: the robot brakes (fallback "brake").
- Goal: the world judges the AXLE centre within e_ref; within reached_radius the robot stops and
  holds (phase "reached") until it is pushed out beyond e_ref.
- Holds are no refuge: in any of them a robot that something closes on gets out of its way
  (robot_agent.hold_escape, fallback "escape"; hold_escape).
- Heading: theta is unwrapped across steps so warm starts never jump by 2 pi.
- Failures never reach the robot: the command is always finite and within bounds (see Nmpc).

The plan returned is the predicted AXLE trajectory (x, y, theta), Np + 1 rows, first row now (with
command_latency: where the robot will be when this command acts).
"""

from __future__ import annotations

import math
import time

import numpy as np

from robot_agent import barrier_export
from robot_agent.barrier_source import BarrierReading, barrier_source
from robot_agent.dwa import unicycle_arcs
from robot_agent.goal_latch import PHASE_NAVIGATING, PHASE_REACHED, GoalLatch
from robot_agent.hold_escape import FALLBACK_ESCAPE, HoldEscape
from robot_agent.local_planner import LocalPlanner
from robot_agent.nmpc import Nmpc, NmpcResult
from robot_agent.nmpc_model import BarrierModel, lookahead_state
from robot_agent.observation import Pose, Scan, checked_goal, sensor_pose
from robot_agent.reference import ReferenceShaper, position_scale
from robot_agent.safety_monitor import SafetyMonitor
from robot_agent.settings import ControllerSettings
from robot_agent.step_result import Diagnostics, StepResult, check_finite_pose, monitored
from robot_agent.tracker import Track, Tracker


def _finite(value: float) -> float:
    value = float(value)
    return value if math.isfinite(value) else 0.0


class Controller:
    """The NMPC-LBF controller of one robot. Build once per process (the solver is built here)."""

    def __init__(
        self,
        settings: ControllerSettings | None = None,
        goal: tuple[float, ...] | None = None,
        learner_process: bool = False,
    ):
        self.settings = settings or ControllerSettings()
        #: where the barrier comes from (robot_agent.barrier_source): learned, from the scan, or none;
        #: learned in a process of its own with `learner_process` (robot_agent.learner_process)
        self.barrier_source = barrier_source(self.settings, learner_process)
        self.barrier_kind = self.barrier_source.kind  # "learned", "scan" or "none"
        self.learner = self.barrier_source.learner  # the online learner, None unless the barrier is learned
        self.barrier_model = self.barrier_source.model  # the barrier's h(params, p), for the NMPC
        self.nmpc = Nmpc(self.settings.nmpc, self.barrier_model)
        #: subgoals from the robot's own scans (robot_agent.local_planner), None with planner "none"
        self.planner = (
            LocalPlanner(self.settings.local_planner) if self.settings.local_planner.planner == "grid" else None
        )
        #: moving obstacles from this robot's scans (robot_agent.tracker); needs the planner's grid
        self.tracker = Tracker(self.settings.tracker) if self.nmpc.n_tracks and self.planner is not None else None
        self.shaper = ReferenceShaper(self.settings, self.barrier_model, self.planner)
        #: the last check of every command, on the raw scan (robot_agent.safety_monitor)
        self.monitor = SafetyMonitor(
            self.settings.monitor,
            self.settings.nmpc.dt,
            command_latency=self.settings.command_latency,
            objects=self.settings.tracker,
        )
        #: what a holding robot does about what closes on it (robot_agent.hold_escape), None when off
        self.hold_escape = (
            HoldEscape(self.settings.nmpc, self.settings.sampling.delta, self.settings.monitor.monitor_margin)
            if self.settings.hold_escape
            else None
        )
        self._escaped = False  # whether this step's command is a hold's escape
        self.tracks: list[Track] = []
        self.subgoal: tuple[float, float] | None = None
        self.local_path: np.ndarray | None = None
        self.goal: tuple[float, ...] | None = None
        self._goal_latch = GoalLatch(self.settings.reached_radius, self.settings.nmpc.e_ref)
        self._step = 0
        self._theta: float | None = None
        self.stale_brakes = 0
        self._next_t = math.nan  # the step after the last: learn() waits if the barrier would be too old then
        self._scan_stamp: float | None = None  # the stamp of the newest scan seen
        self._sent: list[tuple[float, float, float]] = []  # (t, v, w) of the last commands let out
        #: enough of them to cover the latency and odometry up to 0.5 s old
        self._sent_slots = max(8, math.ceil((self.settings.command_latency + 0.5) / self.settings.nmpc.dt) + 2)
        self._pending: tuple[Scan, Pose] | None = None  # the scan `learn` trains on
        self._plan_pending: tuple[Scan, Pose] | None = None  # the scan `learn` plans on (planner_after_command)
        self.plan_ms = 0.0  # the local planner's wall time in the last step() or learn() call, ms
        self.plan_cpu_ms = 0.0  # and its thread CPU time
        self.track_ms = 0.0  # wall time of the last tracker update, ms
        if goal is not None:
            self.set_goal(goal)

    # ---- public API ----------------------------------------------------------------------------

    def set_goal(self, goal: tuple[float, ...] | None) -> None:
        """(x, y) or (x, y, theta) in the odometry frame; None stops the robot (phase "idle")."""
        goal = checked_goal(goal)
        if goal != self.goal:
            self.goal = goal
            self._goal_latch.reached = False
            self.nmpc.reset_warm_start()
            self.shaper.reset()
            if self.planner is not None:
                self.planner.reset()
                self.subgoal = self.local_path = None  # the old goal's: steer at the goal until planned

    @property
    def updates(self) -> int:
        """Barrier updates run (trained, or skipped by the fit check)."""
        return self.barrier_source.updates

    @property
    def backups(self) -> int:
        """Back-up recoveries started (robot_agent.reference)."""
        return self.shaper.backups

    @property
    def detour(self) -> float:
        """The share of the right-hand detour applied now, 0..1."""
        return self.shaper.detour

    def barrier_snapshot(self) -> barrier_export.BarrierSnapshot | None:
        """The barrier network the next step will use (layer sizes, weights, input transform, and
        the stamp of the scan it was trained on); None without a learned barrier."""
        return self.barrier_source.snapshot

    def barrier_in_use(self, scan: Scan, scan_pose: Pose) -> tuple[BarrierModel, np.ndarray] | None:
        """The barrier model and parameter vector a solve on `scan` seen from `scan_pose` uses now:
        the learned weights (before learn(): those of the step just run), or that scan's h; None
        without a barrier (no_barrier)."""
        params = self.barrier_source.current_params(scan, scan_pose)
        return None if params is None else (self.barrier_model, params)

    def learn(self) -> None:
        """Train on the scan of the last `step` (no-op if already done); with planner_after_command,
        plan on that scan first. Call it after publishing that step's command."""
        self.plan_ms = self.plan_cpu_ms = 0.0
        self._plan_after_command()
        self._learn_pending(wait_if_old_at=self._next_t)

    def _plan_after_command(self) -> None:
        if self._plan_pending is not None:
            scan, pose = self._plan_pending
            self._plan_pending = None
            self._plan(scan, pose)

    def _learn_pending(self, wait_if_old_at: float = math.nan) -> None:
        """Learn the pending scan. With learner_waits off a learner process's late update stays
        pending (the next step solves with the barrier it has; a newer scan replaces it), unless
        that barrier would be past the age bar at `wait_if_old_at`: then it is waited for here,
        after the command is out, so that a late update delays the next tick (which reads fresh
        odometry) rather than making it brake. Waiting before a solve instead sent commands
        computed for a state 0.1-0.2 s gone (swap8 in realtime: contact)."""
        if self._pending is not None:
            scan, pose = self._pending
            wait = self.settings.learner_waits or self._too_old_at(wait_if_old_at, scan)
            if self.barrier_source.learn(scan, pose, wait=wait):
                self._pending = None

    def _too_old_at(self, t: float, scan: Scan) -> bool:
        snapshot = self.barrier_source.snapshot
        return snapshot is not None and t - snapshot.stamp > self._max_barrier_age(scan)

    def close(self) -> None:
        """Release the barrier's resources (a background thread, if any)."""
        self.barrier_source.close()

    def step(self, scan: Scan, pose: Pose, scan_pose: Pose | None = None, t: float | None = None) -> StepResult:
        """One control step at time `t` (default: the scan's stamp): solve the NMPC from `pose`
        (the newest odometry) with the newest barrier and return the command to apply.

        `scan` is the newest scan and `scan_pose` the odometry pose at its stamp (default `pose`);
        a scan seen before (same stamp) is neither learned nor perceived again, so the control
        rate is not tied to the scan rate. The barrier used is the one trained on the previous
        scan; a new scan is kept for `learn()`, which the caller runs after publishing the command
        (if it does not, the next `step` runs it first). With train_before_solve a new scan is
        learned first.
        """
        t_start = time.perf_counter()
        self.plan_ms = self.plan_cpu_ms = 0.0
        check_finite_pose(pose)
        scan_pose = sensor_pose(scan_pose or pose, self.settings.lidar_offset)
        t = scan.stamp if t is None else t
        self._next_t = t + self.settings.nmpc.dt
        new_scan = scan.stamp != self._scan_stamp
        self._scan_stamp = scan.stamp
        self._plan_after_command()  # what `learn` was to do after the previous command, if it was not called
        self._learn_pending()
        if self.settings.train_before_solve and new_scan:
            self._pending = (scan, scan_pose)
            self._learn_pending()
        elif new_scan:  # learned after the command; a learner process starts on it now
            self._pending = (scan, scan_pose)
            self.barrier_source.begin(scan, scan_pose)
        theta = self._unwrap(pose.theta)
        axle = self._predicted(np.array([pose.x, pose.y, theta]), pose.stamp, t)
        barrier = self.barrier_source.read(t, scan, scan_pose)
        state = lookahead_state(axle[0], axle[1], axle[2], self.settings.nmpc.lookahead)
        goal_distance = self._goal_distance(axle)
        phase = self._goal_latch.phase(self.goal is not None, goal_distance, barrier.ready)
        if new_scan:
            self._perceive(scan, scan_pose)
        stale = barrier.age_s > self._max_barrier_age(scan)
        command, plan, solve = self._act(phase, stale, t, axle, state, barrier.params, goal_distance)
        diagnostics = self._diagnostics(phase, stale, barrier, solve, state, goal_distance, t_start)
        self._step += 1
        result = self._result((_finite(command[0]), _finite(command[1])), plan, diagnostics)
        result = monitored(result, self.monitor, scan, scan_pose, pose, t)
        self._sent = [*self._sent[1 - self._sent_slots :], (t, *result.command)]
        return result

    def _predicted(self, axle: np.ndarray, stamp: float, t: float) -> np.ndarray:
        """The axle pose (x, y, theta) of odometry stamped `stamp`, moved on to when this step's
        command takes effect (t + command_latency) with the commands already sent, each acting
        command_latency after it left. Nothing to do with fresh odometry and no latency."""
        end = t + self.settings.command_latency
        if end - stamp <= 1e-9 or not self._sent:
            return axle
        latency = self.settings.command_latency
        x, y, theta = axle
        now = stamp
        for i, (sent, v, w) in enumerate(self._sent):
            start = max(now, sent + latency)
            stop = min(end, self._sent[i + 1][0] + latency) if i + 1 < len(self._sent) else end
            if stop <= start:
                continue
            dx, dy, theta = unicycle_arcs(np.array([v]), np.array([w]), theta, np.array([stop - start]))[0, 0]
            x, y = x + dx, y + dy
            now = stop
        return np.array([x, y, theta])

    def _max_barrier_age(self, scan: Scan) -> float:
        """A barrier older than one scan period plus Ts is not used (2 Ts when the scan comes
        every period): the robot brakes instead."""
        dt = self.settings.nmpc.dt
        return max(scan.scan_time, dt) + dt + 1e-9

    # ---- one step's parts ----------------------------------------------------------------------

    def _perceive(self, scan: Scan, pose: Pose) -> None:
        """Tracks of moving obstacles, then the local planner's subgoal, from this scan (the
        subgoal after the command with planner_after_command)."""
        self._track(scan, pose)
        if self.hold_escape is not None:
            self.hold_escape.observe(scan, pose)
        if self.planner is not None and self.goal is not None:
            if self.settings.local_planner.planner_after_command:
                self._plan_pending = (scan, pose)
            else:
                self._plan(scan, pose)

    def _act(self, phase: str, stale: bool, t: float, axle, state, params, goal_distance: float) -> tuple:
        """(command, axle plan, NMPC result or None) for this phase: the solve only when navigating
        with a fresh barrier; otherwise a hold (`_hold`), with a cold warm start except when reached."""
        self._escaped = False
        if phase == PHASE_NAVIGATING and stale:
            self.nmpc.reset_warm_start()
            self.stale_brakes += 1
            return self._hold(t, axle)
        if phase != PHASE_NAVIGATING:
            if phase != PHASE_REACHED:
                self.nmpc.reset_warm_start()
            return self._hold(t, axle)
        reference, heading_weight = self.shaper.shape(
            t, axle, state, params, self.goal, self.subgoal, goal_distance, self.tracks
        )
        scale = position_scale(self.settings, goal_distance)
        solve = self.nmpc.solve(state, reference, params, heading_weight, scale, self._track_rows(t))
        return solve.command, self._axle_plan(solve.states), solve

    def _hold(self, t: float, axle) -> tuple:
        """A hold's (command, axle plan, None): standing still, unless something closes on the robot
        and hold_escape gets it out of the way."""
        escape = self.hold_escape.command(axle, self._track_rows(t)) if self.hold_escape is not None else None
        if escape is None:
            return (0.0, 0.0), np.tile(axle, (self.settings.nmpc.horizon + 1, 1)), None
        self._escaped = True
        return escape.command, escape.plan[: self.settings.nmpc.horizon + 1], None

    def _diagnostics(
        self, phase: str, stale: bool, barrier: BarrierReading, solve: NmpcResult | None, state, goal_distance, t_start
    ) -> Diagnostics:
        if solve is not None:
            min_h = solve.min_predicted_h
        elif barrier.params is not None:
            min_h = float(self.barrier_model.evaluate(barrier.params, state[None, :2])[0])
        else:
            min_h = 0.0
        stats = barrier.stats
        return Diagnostics(
            step=self._step,
            phase=phase,
            sample_ms=barrier.sample_ms,
            train_ms=barrier.train_ms,
            solve_ms=solve.solve_ms if solve else 0.0,
            step_ms=1000 * (time.perf_counter() - t_start),
            solver_status=solve.status if solve else "",
            solver_success=bool(solve.success) if solve else False,
            solver_iterations=int(solve.iterations) if solve else 0,
            barrier_loss=_finite(getattr(stats, "loss", 0.0)),
            barrier_accuracy=_finite(getattr(stats, "accuracy", 0.0)),
            false_safe_rate=_finite(getattr(stats, "false_safe_rate", 0.0)),
            false_safe_rate_near=_finite(getattr(stats, "false_safe_rate_near", 0.0)),
            barrier_trusted=barrier.trusted,
            barrier_age_s=_finite(max(0.0, barrier.age_s)),
            min_predicted_h=_finite(min_h),
            max_slack=_finite(solve.max_slack) if solve else 0.0,
            fallback=solve.fallback if solve else self._hold_fallback(phase, stale),
            fallbacks_total=self.nmpc.fallbacks + (self.hold_escape.escapes if self.hold_escape else 0),
            solver_failures_total=self.nmpc.solver_failures,
            goal_distance_m=_finite(goal_distance),
        )

    def _hold_fallback(self, phase: str, stale: bool) -> str:
        """A step without a solve: "escape" when it escaped, "brake" on a stale barrier, else ""."""
        if self._escaped:
            return FALLBACK_ESCAPE
        return "brake" if phase == PHASE_NAVIGATING and stale else ""

    def _result(self, command: tuple[float, float], plan: np.ndarray, diagnostics: Diagnostics) -> StepResult:
        if self.planner is None:
            return StepResult(command=command, plan=plan, diagnostics=diagnostics)
        return StepResult(
            command=command,
            plan=plan,
            diagnostics=diagnostics,
            subgoal=self.subgoal if self.subgoal is not None else (self.goal[:2] if self.goal else None),
            local_path=self.local_path,
            tracks=tuple(self.tracks),
        )

    # ---- helpers -------------------------------------------------------------------------------

    def _plan(self, scan: Scan, pose: Pose) -> None:
        """The local planner's step on this scan: the subgoal and path the solve steers by."""
        t_plan, c_plan = time.perf_counter(), time.thread_time()
        planned = self.planner.step(scan, pose, self.goal)
        self.plan_ms += 1000 * (time.perf_counter() - t_plan)
        self.plan_cpu_ms += 1000 * (time.thread_time() - c_plan)
        self.subgoal = None if planned.subgoal is None else (float(planned.subgoal[0]), float(planned.subgoal[1]))
        self.local_path = planned.path

    def _track(self, scan: Scan, pose: Pose) -> None:
        """Update the moving-obstacle tracks from this scan against the planner's grid as it was
        before this scan (a return in a cell that is not a saturated obstacle may be moving)."""
        if self.tracker is None:
            return
        t0 = time.perf_counter()
        grid = self.planner.grid
        if grid.stamp is not None:
            self.tracker.step(scan, pose, grid.evidence_at)
        self.tracks = self.tracker.moving(pose.x, pose.y, self.nmpc.n_tracks)
        self.track_ms = 1000 * (time.perf_counter() - t0)

    def _track_rows(self, t: float) -> np.ndarray | None:
        """The NMPC's rows (cx, cy, vx, vy, R) of the tracks: each centre moved on at its velocity
        from the scan it was seen in to when this step's command acts (t + command_latency: the
        plan's first state; up to 0.25 s, 5 cm, under tb3_burger), and R = the track's radius +
        delta, the clearance the learned barrier keeps from a static return."""
        if not self.tracks:
            return None
        delta = self.settings.sampling.delta
        now = t + self.settings.command_latency
        return np.array([[*tr.predicted(now - tr.t), *tr.velocity, tr.radius + delta] for tr in self.tracks])

    def _unwrap(self, theta: float) -> float:
        if self._theta is None:
            self._theta = math.atan2(math.sin(theta), math.cos(theta))
        else:
            self._theta += math.remainder(theta - self._theta, 2 * math.pi)
        return self._theta

    def _goal_distance(self, axle: np.ndarray) -> float:
        if self.goal is None:
            return 0.0
        return math.hypot(axle[0] - self.goal[0], axle[1] - self.goal[1])

    def _axle_plan(self, states: np.ndarray) -> np.ndarray:
        a = self.settings.nmpc.lookahead
        plan = states.copy()
        plan[:, 0] -= a * np.cos(states[:, 2])
        plan[:, 1] -= a * np.sin(states[:, 2])
        return plan
