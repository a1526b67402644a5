"""One robot's NMPC-LBF controller as a plain object: scan + pose in, command + plan + diagnostics out.

Data flow (the paper's Algorithm 1, one loop iteration), for the learned barrier:
    scan, pose -> sampling.sample_scan -> samples -> BarrierLearner.update -> barrier snapshot
               -> Nmpc.solve (barrier condition with the snapshot's weights) -> command (v, w)
By default `step` solves with the barrier of the previous scan and `learn` (after the command is
out) trains on this one: the control latency is the solve alone, the barrier is Ts old (the bar
is 2 Ts), and everything stays in one thread (a training thread beside the solver measured
slower here: GIL and two shared cores). `train_before_solve` gives the paper's order.

The same NMPC serves the evaluation's other barrier sources (ControllerSettings.barrier_source,
chosen by robot_agent.methods): "scan" solves with robot_agent.scan_barrier's h computed from
this very scan (age 0, nothing to learn, no start-up hold), "none" solves without any barrier
(barrier_condition false; no detour, no start-up hold). For both, learn() does nothing and
barrier_snapshot() is None.

Decisions the paper leaves open:
- Start-up: the robot is held still (command (0, 0), phase "learning") until the learner says its
  barrier is trustworthy (judged by its false-safe rate, see robot_agent.barrier).
- Goal: the world judges success by the AXLE CENTRE within e_ref of the goal, while the NMPC
  controls the look-ahead point p = axle + a (cos th, sin th). The reference for p is therefore the
  goal shifted by a along the current heading, so the axle (not p) converges to the goal. Within
  `reached_radius` (< e_ref) of the goal the robot stops and holds (phase "reached"); it resumes
  only if it is pushed out beyond e_ref. Within goal_align_radius the heading is also pulled onto
  the goal's bearing (or its opposite, to back in): p's cost alone barely pays for the turn when
  the goal is beside or behind the robot, which then crept past its goal (goal_align_weight 0 is
  the paper).
- Deadlocks (robots nose to nose, symmetric crossings): the right-hand rule, without any
  communication. While the straight path to the goal is blocked in the learned barrier, the goal
  direction is rotated clockwise (ControllerSettings.detour_angle), and the NMPC cost prefers
  w < 0 where the barrier is nearly active (NmpcSettings.side_bias). Every robot thus passes on
  the right and head-on pairs or crossings circulate. detour_angle = side_bias = 0 is the paper.
  Optionally (detour_ignores_static, off: it traded one door stall for another), settled walls
  in the planner's grid do not count as blocking.
- Local minima (a wall with a door, a cup, an obstacle across the straight line): with planner
  "grid" (the default) robot_agent.local_planner builds an occupancy grid from this robot's own
  scans and gives a subgoal on a path to the goal; the NMPC's reference is that subgoal instead of
  the goal (the goal itself whenever the straight line to it is free). While it heads for a
  subgoal off the straight line, the right-hand detour is off (the subgoal is already the way
  around; rotating it aimed the robot at the obstacle's corner). planner "none" is the paper.
- Stalls: a robot standing still for stall_backup_s against its barrier, no moving track near,
  backs up stall_backup_distance and plans afresh (Nav2's BackUp recovery; 0 is the paper).
- Moving obstacles (other robots among them): robot_agent.tracker finds small clusters of the
  scan whose returns land where the planner's grid holds no settled obstacle, tracks them with a
  constant-velocity filter, and the NMPC keeps clear of the nearest track_slots of them along
  their predicted paths (a time-varying barrier condition each, see robot_agent.nmpc). Without
  the planner's grid (planner "none") nothing is tracked: the paper's problem.
- Heading: theta is unwrapped across steps so warm starts never jump by 2 pi; a goal heading, if
  given, is taken modulo 2 pi nearest the current heading, and its weight is 0 otherwise.
- Failures never reach the robot: the command is always finite and within bounds (see Nmpc).
- The garbage collector: after the solver and the network are built, the heap is frozen
  (gc.freeze): the collector's older generations no longer rescan torch's and CasADi's
  long-lived objects, which cost pauses of up to 9 ms in the loop (gen 2 up to 290 ms).
  Measured on the bench sequence (300 steps, construction included): 295 gen-0, 27 gen-1 (43 ms
  in all, up to 9 ms each) and 3 gen-2 collections (up to 290 ms) before; after, 6 gen-0 (0.5 ms).
- Diagnostics report the barrier's age and the timings of the update that produced it.
  A scan with no valid ray (all NaN, say) trains nothing; if the barrier is then older than
  2 Ts the robot brakes (fallback "brake") rather than trust it.

The plan returned is the predicted AXLE trajectory (x, y, theta), Np + 1 rows, first row now.
"""

from __future__ import annotations

import gc
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from robot_agent import barrier_export
from robot_agent.barrier import BarrierLearner
from robot_agent.local_planner import LocalPlanner
from robot_agent.nmpc import BarrierModel, NetworkBarrier, Nmpc, lookahead_state
from robot_agent.observation import Pose, Scan, checked_goal
from robot_agent.sampling import sample_scan
from robot_agent.scan_barrier import ScanBarrier
from robot_agent.settings import ControllerSettings
from robot_agent.tracker import Track, Tracker, cluster_indices, scan_points

PHASE_IDLE, PHASE_LEARNING, PHASE_NAVIGATING, PHASE_REACHED = "idle", "learning", "navigating", "reached"


@dataclass(frozen=True)
class Diagnostics:
    """One control step; exactly the fields of nmpc_lbf_msgs/msg/NmpcDiagnostics without header.

    Unknown values are 0.0 (never NaN). goal_distance_m is the AXLE centre's distance to the goal
    (the world's success test), 0.0 without a goal.
    """

    step: int
    phase: str
    sample_ms: float
    train_ms: float
    solve_ms: float
    step_ms: float
    solver_status: str
    solver_success: bool
    solver_iterations: int
    barrier_loss: float
    barrier_accuracy: float
    false_safe_rate: float
    false_safe_rate_near: float
    barrier_trusted: bool
    barrier_age_s: float
    min_predicted_h: float
    max_slack: float
    fallback: str
    fallbacks_total: int
    solver_failures_total: int
    goal_distance_m: float
    cpu_ms: float = 0.0  # the agent process's CPU time of the previous control cycle (the node fills it in)


@dataclass(frozen=True)
class StepResult:
    command: tuple[float, float]  # (v m/s, w rad/s), always finite and within the robot's bounds
    plan: np.ndarray  # (Np + 1, 3) predicted axle poses (x, y, theta), row 0 = now
    diagnostics: Diagnostics
    subgoal: tuple[float, float] | None = None  # where the NMPC heads (the local planner's), None = no planner
    local_path: np.ndarray | None = None  # (N, 2) the local planner's path, robot first; None = no planner
    tracks: tuple[Track, ...] = ()  # the moving obstacles the NMPC kept clear of in this step


def _finite(value: float) -> float:
    value = float(value)
    return value if math.isfinite(value) else 0.0


class Controller:
    """The NMPC-LBF controller of one robot. Build once per process (the solver is built here)."""

    def __init__(self, settings: ControllerSettings | None = None, goal: tuple[float, ...] | None = None):
        self.settings = settings or ControllerSettings()
        self.source = self.settings.barrier_source
        #: the online learner of the barrier network, None unless barrier_source is "learned"
        self.learner = BarrierLearner(self.settings.barrier) if self.source == "learned" else None
        self.barrier_model: BarrierModel
        if self.source == "scan":
            self.barrier_model = ScanBarrier(self.settings.scan_barrier, self.settings.sampling.delta)
        else:
            self.barrier_model = NetworkBarrier(tuple(self.settings.barrier.layer_sizes))
        self.nmpc = Nmpc(self.settings.nmpc, self.barrier_model)
        #: subgoals from the robot's own scans (robot_agent.local_planner), None with planner "none"
        self.planner = (
            LocalPlanner(self.settings.local_planner) if self.settings.local_planner.planner == "grid" else None
        )
        #: moving obstacles from this robot's scans (robot_agent.tracker); needs the planner's grid
        self.tracker = Tracker(self.settings.tracker) if self.nmpc.n_tracks and self.planner is not None else None
        self.tracks: list[Track] = []
        self.subgoal: tuple[float, float] | None = None
        self.local_path: np.ndarray | None = None
        self.goal: tuple[float, ...] | None = None
        self._reached = False
        self._step = 0
        self._theta: float | None = None
        #: a barrier older than this (s of scan time) is not used: the robot brakes instead
        self.max_barrier_age_s = 2 * self.settings.nmpc.dt + 1e-9
        self.stale_brakes = 0
        self._pending: tuple[Scan, Pose] | None = None
        self._plan_pending: tuple[Scan, Pose] | None = None  # plan_after_command: the scan to plan on
        self._snapshot = self.learner.snapshot() if self.learner is not None else None
        self._params = barrier_export.barrier_parameters(self._snapshot) if self._snapshot is not None else None
        self.detour = 0.0  # 0..1, share of detour_angle applied now
        self._observation: tuple[Scan, Pose] | None = None  # this step's, for detour_ignores_static
        self.plan_ms = 0.0  # wall time of the last local planner call, ms
        self.plan_cpu_ms = 0.0  # and its thread CPU time
        self.track_ms = 0.0  # wall time of the last tracker update, ms
        self._last_update: tuple[object, float, float] = (None, 0.0, 0.0)
        self._axle_history: deque[tuple[float, float, float]] = deque()  # (t, x, y) while navigating
        self._backup: tuple[float, np.ndarray] | None = None  # (until t, reference) while backing up
        self.backups = 0
        self.updates = 0  # barrier updates run (trained or skipped by the fit check)
        if goal is not None:
            self.set_goal(goal)
        # The solver and torch leave a large heap of long-lived objects; the collector's older
        # generations rescanned it every few steps (pauses up to 9 ms in the loop, gen 2 up to
        # 290 ms). Frozen, they are never scanned again: only what the steps allocate is.
        gc.collect()
        gc.freeze()

    # ---- public API ----------------------------------------------------------------------------

    def set_goal(self, goal: tuple[float, ...] | None) -> None:
        """(x, y) or (x, y, theta) in the odometry frame; None stops the robot (phase "idle")."""
        goal = checked_goal(goal)
        if goal != self.goal:
            self.goal = goal
            self._reached = False
            self.nmpc.reset_warm_start()
            self._axle_history.clear()
            self._backup = None
            if self.planner is not None:
                self.planner.reset()
                self.subgoal = self.local_path = None  # the old goal's: steer at the goal until planned

    def barrier_snapshot(self) -> barrier_export.BarrierSnapshot | None:
        """The barrier network the next step will use (layer sizes, weights, input transform, and
        the stamp of the scan it was trained on); None without a learned barrier."""
        return self._snapshot

    def learn(self) -> None:
        """Plan on and sample and train on the scan of the last `step` (no-op if already done). Call
        it after publishing that step's command."""
        if self._plan_pending is not None:
            scan, pose = self._plan_pending
            self._plan_pending = None
            self._plan(scan, pose)
        if self._pending is None:
            return
        scan, pose = self._pending
        self._pending = None
        if self.learner is None:
            return
        t0 = time.perf_counter()
        samples = sample_scan(scan, pose, self.settings.sampling)  # labelled as far as the learner asks
        t1 = time.perf_counter()
        # A scan without one valid ray teaches nothing: keep the previous barrier (it ages).
        stats = self.learner.update(samples, scan.stamp) if len(samples) else None
        self.updates += stats is not None
        t2 = time.perf_counter()
        label_ms = samples.label_ms  # labelling happens inside update: count it as sampling
        self._last_update = (stats, 1000 * (t1 - t0) + label_ms, 1000 * (t2 - t1) - label_ms)
        snapshot = self.learner.snapshot()  # exported here, off the latency path
        if self._snapshot is None or snapshot.weights is not self._snapshot.weights:
            self._params = barrier_export.barrier_parameters(snapshot)  # a skip keeps the weights
        self._snapshot = snapshot

    def _plan(self, scan: Scan, pose: Pose) -> None:
        """The local planner's step on this scan: the subgoal and path the next solve steers by."""
        t_plan, c_plan = time.perf_counter(), time.thread_time()
        planned = self.planner.step(scan, pose, self.goal)
        self.plan_ms = 1000 * (time.perf_counter() - t_plan)
        self.plan_cpu_ms = 1000 * (time.thread_time() - c_plan)
        self.subgoal = None if planned.subgoal is None else (float(planned.subgoal[0]), float(planned.subgoal[1]))
        self.local_path = planned.path

    def _learns_on(self, scan: Scan, ready: bool) -> bool:
        """Whether `learn` trains on this scan: always during start-up; else when, without it, the
        barrier would be more than learn_period Ts old at the next step (ControllerSettings)."""
        period = self.settings.learn_period
        if period == 1 or not ready or self._snapshot is None or not math.isfinite(self._snapshot.stamp):
            return True
        return scan.stamp - self._snapshot.stamp > (period - 1) * self.settings.nmpc.dt + 1e-9

    def close(self) -> None:
        """Release the learner's resources (a background thread, if any)."""
        close = getattr(self.learner, "close", None) if self.learner is not None else None
        if close is not None:
            close()

    def step(self, scan: Scan, pose: Pose) -> StepResult:
        """One control step: solve the NMPC with the newest barrier and return the command to apply.

        Default order (ControllerSettings.train_before_solve false): the barrier used is the one
        trained on the previous scan (age Ts), and this scan is kept for `learn()`, which the
        caller runs after publishing the command, so training is off the latency path. If the
        caller does not, the next `step` runs it first. With train_before_solve (the paper's
        Algorithm 1) this scan is learned first and then the NMPC is solved (age 0).
        """
        t_start = time.perf_counter()
        if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.theta)):
            raise ValueError(f"pose must be finite, got ({pose.x}, {pose.y}, {pose.theta})")
        self.learn()
        if self.settings.train_before_solve:
            self._pending = (scan, pose)
            self.learn()
        theta = self._unwrap(pose.theta)
        axle = np.array([pose.x, pose.y, theta])
        stats, sample_ms, train_ms = self._last_update
        self._last_update = (stats, 0.0, 0.0)  # each update's times are reported once

        if self.learner is not None:
            trusted = bool(self.learner.trusted)
            ready = bool(getattr(self.learner, "ready", trusted))  # trusted once: start-up is over
            snapshot = self._snapshot
            params = self._params if ready else None
            age = scan.stamp - snapshot.stamp if math.isfinite(snapshot.stamp) else math.inf
        elif self.source == "scan":  # this scan's returns are the barrier: nothing to wait for
            t_sample = time.perf_counter()
            params = self.barrier_model.parameters(scan, pose)
            stats, sample_ms, train_ms = None, 1000 * (time.perf_counter() - t_sample), 0.0
            trusted = ready = True
            age = 0.0
        else:  # no barrier at all
            params, trusted, ready, age = None, False, True, 0.0
        a = self.settings.nmpc.lookahead
        state = lookahead_state(pose.x, pose.y, theta, a)
        goal_distance = self._goal_distance(axle)

        phase = self._phase(goal_distance, ready)
        self._track(scan, pose)
        self._observation = (scan, pose)
        if self.planner is not None and self.goal is not None:
            if self.settings.plan_after_command:
                self._plan_pending = (scan, pose)  # planned in learn(): this step steers by the last plan
            else:
                self._plan(scan, pose)
        stale = age > self.max_barrier_age_s
        solve = None
        if phase == PHASE_NAVIGATING and stale:
            command, plan = (0.0, 0.0), np.tile(axle, (self.settings.nmpc.horizon + 1, 1))
            self.nmpc.reset_warm_start()
            self.stale_brakes += 1
        elif phase == PHASE_NAVIGATING:
            reference, heading_weight = self._reference(axle, self._heading_point())
            reference = self._detour(reference, state, params, goal_distance)
            backup = self._stall_backup(scan.stamp, axle, state, params)
            if backup is not None:
                reference, heading_weight = backup, 0.0
            solve = self.nmpc.solve(
                state,
                reference,
                params,
                heading_weight,
                self._position_scale(goal_distance),
                self._track_rows(),
            )
            command = solve.command
            plan = self._axle_plan(solve.states)
        else:
            command = (0.0, 0.0)
            plan = np.tile(axle, (self.settings.nmpc.horizon + 1, 1))
            if phase != PHASE_REACHED:
                self.nmpc.reset_warm_start()

        if solve is not None:
            min_h = solve.min_predicted_h
        elif params is not None:
            min_h = float(self.barrier_model.evaluate(params, state[None, :2])[0])
        else:
            min_h = 0.0
        if not self.settings.train_before_solve and self._learns_on(scan, ready):
            self._pending = (scan, pose)
        diagnostics = Diagnostics(
            step=self._step,
            phase=phase,
            sample_ms=sample_ms,
            train_ms=train_ms,
            solve_ms=solve.solve_ms if solve else 0.0,
            step_ms=1000 * (time.perf_counter() - t_start),
            solver_status=solve.status if solve else "",
            solver_success=bool(solve.success) if solve else False,
            solver_iterations=int(solve.iterations) if solve else 0,
            barrier_loss=_finite(getattr(stats, "loss", 0.0)),
            barrier_accuracy=_finite(getattr(stats, "accuracy", 0.0)),
            false_safe_rate=_finite(getattr(stats, "false_safe_rate", 0.0)),
            false_safe_rate_near=_finite(getattr(stats, "false_safe_rate_near", 0.0)),
            barrier_trusted=trusted,
            barrier_age_s=_finite(max(0.0, age)),
            min_predicted_h=_finite(min_h),
            max_slack=_finite(solve.max_slack) if solve else 0.0,
            fallback=solve.fallback if solve else ("brake" if phase == PHASE_NAVIGATING and stale else ""),
            fallbacks_total=self.nmpc.fallbacks,
            solver_failures_total=self.nmpc.solver_failures,
            goal_distance_m=_finite(goal_distance),
        )
        self._step += 1
        v, w = command
        command = (_finite(v), _finite(w))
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

    def _track_rows(self) -> np.ndarray | None:
        """The NMPC's rows (cx, cy, vx, vy, R) of the tracks: R = the track's radius + delta, the
        clearance the learned barrier keeps from a static return."""
        if not self.tracks:
            return None
        delta = self.settings.sampling.delta
        return np.array([[*tr.position, *tr.velocity, tr.radius + delta] for tr in self.tracks])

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

    def _phase(self, goal_distance: float, trusted: bool) -> str:
        if self.goal is None:
            return PHASE_IDLE
        if not trusted:
            return PHASE_LEARNING
        if self._reached and goal_distance > self.settings.nmpc.e_ref:
            self._reached = False  # pushed away: go back
        if goal_distance <= self.settings.reached_radius:
            self._reached = True
        return PHASE_REACHED if self._reached else PHASE_NAVIGATING

    def _heading_point(self) -> tuple[float, ...]:
        """The goal, or the local planner's subgoal while that is not the goal itself."""
        if self.subgoal is None or math.dist(self.subgoal, self.goal[:2]) < 1e-6:
            return self.goal
        return self.subgoal

    def _reference(self, axle: np.ndarray, target: tuple[float, ...] | None = None) -> tuple[np.ndarray, float]:
        """Reference for the look-ahead point: the target (default the goal) shifted by a along the
        heading it will have. A subgoal (2 values) carries no heading; a goal without one, near
        enough, the heading that faces it (see _goal_alignment)."""
        target = self.goal if target is None else target
        theta = float(axle[2])
        a = self.settings.nmpc.lookahead
        if len(target) == 3:
            goal_theta = theta + math.remainder(target[2] - theta, 2 * math.pi)
            weight = self.settings.nmpc.q_weights[2]
        else:
            goal_theta, weight = self._goal_alignment(axle, target)
        return np.array(
            [target[0] + a * math.cos(goal_theta), target[1] + a * math.sin(goal_theta), goal_theta]
        ), weight

    def _goal_alignment(self, axle: np.ndarray, target: tuple[float, ...]) -> tuple[float, float]:
        """(heading, weight) that turn the robot's axis onto the goal when it is near
        (e_ref < distance <= goal_align_radius) and the target is the goal itself: the bearing of
        the goal, or its opposite when reversing is allowed and that is nearer (so it backs in).
        Elsewhere (theta, 0): no heading cost."""
        s, theta = self.settings, float(axle[2])
        goal_distance = math.hypot(target[0] - axle[0], target[1] - axle[1])
        near = s.nmpc.e_ref < goal_distance <= s.goal_align_radius
        if s.goal_align_weight <= 0 or not near or self.goal is None or tuple(target[:2]) != tuple(self.goal[:2]):
            return theta, 0.0
        bearing = math.atan2(target[1] - axle[1], target[0] - axle[0])
        error = math.remainder(bearing - theta, 2 * math.pi)
        if s.nmpc.allow_reverse and abs(error) > math.pi / 2:
            error = math.remainder(error + math.pi, 2 * math.pi)
        return theta + error, s.goal_align_weight

    def _detour(self, reference, state, params, goal_distance) -> np.ndarray:
        """The right-hand rule: rotate the reference clockwise about the robot while the straight
        path to the goal is blocked in the barrier (see ControllerSettings.detour_angle)."""
        s = self.settings
        if s.detour_angle <= 0 or params is None:
            return reference
        to_goal = reference[:2] - state[:2]
        distance = float(np.hypot(*to_goal))
        blocked = 0.0
        # A subgoal around an obstacle is already the way past it: rotating it would aim at the
        # obstacle's corner. The rule stays for the straight line (robots meeting in the open).
        planned = self.planner is not None and self._heading_point() is not self.goal
        if distance > 1e-6 and goal_distance > 2 * s.nmpc.e_ref and not planned:
            reach = min(distance, s.detour_probe)
            probes = state[:2] + np.outer(np.linspace(0.1, 1.0, 8) * reach, to_goal / distance)
            h = np.asarray(self.barrier_model.evaluate(params, probes))
            blocked = float(np.clip((s.detour_h_on - float(np.min(h))) / s.detour_h_on, 0.0, 1.0))
            if blocked > 0 and self._blocked_by_static(probes[int(np.argmin(h))]):
                blocked = 0.0
        self.detour = max(blocked, self.detour - s.detour_release)
        if self.detour <= 0.0:
            return reference
        angle = -s.detour_angle * self.detour  # clockwise: pass on the right
        c, si = math.cos(angle), math.sin(angle)
        rotated = state[:2] + np.array([c * to_goal[0] - si * to_goal[1], si * to_goal[0] + c * to_goal[1]])
        return np.array([rotated[0], rotated[1], reference[2]])

    def _blocked_by_static(self, probe: np.ndarray) -> bool:
        """Whether the scan's returns that make the barrier low at `probe` (within delta +
        detour_h_on of it) are a wall the planner's grid holds as settled (detour_ignores_static):
        all of them in clusters that the tracker calls walls (reaching farther than
        track_max_radius from their centroid), in cells never seen free, and their cells' mean
        evidence at least track_static_evidence. A pillar is settled too but compact; robots
        standing still in a row may be wall-sized, but their cells were free before they came:
        both keep the right-hand rule."""
        s = self.settings
        if not s.detour_ignores_static or self.planner is None or self.planner.grid.stamp is None:
            return False
        returns = scan_points(*self._observation)[0]  # only here: the line is blocked
        near = np.hypot(*(returns - probe).T) <= s.sampling.delta + s.detour_h_on
        if not np.any(near):
            return False
        wall = np.zeros(len(returns), dtype=bool)
        for index in cluster_indices(returns, s.tracker):
            cluster = returns[index]
            wall[index] = np.max(np.hypot(*(cluster - cluster.mean(axis=0)).T)) > s.tracker.track_max_radius
        if not np.all(wall[near]) or np.mean(self.planner.grid.was_free_at(returns[near])) > 0.5:
            return False
        return float(np.mean(self.planner.grid.evidence_at(returns[near]))) >= s.tracker.track_static_evidence

    def _stall_backup(self, t: float, axle: np.ndarray, state: np.ndarray, params) -> np.ndarray | None:
        """The reference behind the robot while it backs out of a static local minimum, else None
        (ControllerSettings.stall_backup_s)."""
        s = self.settings
        if s.stall_backup_s <= 0 or params is None:
            return None
        if self._backup is not None:
            until, reference = self._backup
            if t < until and math.dist(axle[:2], reference[:2]) > 0.05:
                return reference
            self._backup = None
            self._axle_history.clear()
            self.detour = 0.0
            if self.planner is not None:
                self.planner.reset()
            return None
        self._axle_history.append((t, float(axle[0]), float(axle[1])))
        while self._axle_history and self._axle_history[0][0] < t - s.stall_backup_s - 1e-9:
            self._axle_history.popleft()
        first = self._axle_history[0]
        if t - first[0] < s.stall_backup_s - 1e-9 or self.tracks:
            return None
        if max(math.dist(first[1:], p[1:]) for p in self._axle_history) > 0.03:
            return None
        if float(self.barrier_model.evaluate(params, state[None, :2])[0]) > 0.05:
            return None
        theta = float(axle[2])
        back = axle[:2] - s.stall_backup_distance * np.array([math.cos(theta), math.sin(theta)])
        reference, _ = self._reference(axle, (float(back[0]), float(back[1])))  # heading kept
        self._backup = (t + 2.0, reference)
        self.backups += 1
        return reference

    def _position_scale(self, goal_distance: float) -> float:
        s = self.settings
        if s.goal_gain_radius <= 0:
            return 1.0
        return float(np.clip((s.goal_gain_radius / max(goal_distance, 1e-6)) ** 2, 1.0, s.goal_gain_max))

    def _axle_plan(self, states: np.ndarray) -> np.ndarray:
        a = self.settings.nmpc.lookahead
        plan = states.copy()
        plan[:, 0] -= a * np.cos(states[:, 2])
        plan[:, 1] -= a * np.sin(states[:, 2])
        return plan
