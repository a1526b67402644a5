"""The dwa method: a dynamic window approach on the robot's own scan, as a controller object.

Every step: sample (v, w) in the window reachable within one control period from the current
twist under the acceleration limits, roll each out as a unicycle for sim_time, discard the
rollouts that come too close to a LiDAR return, score the rest, send the best one's (v, w).
Vectorized numpy; a few ms a step.

Published defaults it follows (Nav2 DWB, dwb_core::DWBLocalPlanner; the TurtleBot3 Burger's
turtlebot3_navigation2 param/burger.yaml, as in DwaSettings): sim_time 1.7 s, vx_samples 20,
vtheta_samples 40 (the Burger's file has 20 in its older, 40 in its newer versions), acc_lim_x
2.5 m/s^2 (decel_lim_x -2.5), acc_lim_theta 3.2 rad/s^2 (decel -3.2), min_vel_x 0, max_vel_x 0.22,
max_vel_theta 1.0, linear_granularity 0.05, robot_radius 0.105, critics and scales BaseObstacle
0.02, GoalDist 24, GoalAlign 24 (forward_point_distance 0.1), PathDist 32, PathAlign 32,
RotateToGoal 32, Oscillation; inflation cost_scaling_factor 3.0, inflation_radius 0.55.

Where this one differs, and why:
- No costmap: clearance is the exact distance from each rollout pose to the scan's returns (the
  only map a decentralized robot has), not a 5 cm grid's cost. A rollout is admissible only if
  its whole path keeps radius + safety_margin from every return: each checked pose must keep
  sqrt((radius + margin)^2 + (c/2)^2) plus the arc's sagitta (<= 1.2 mm here), c the rollout's
  distance between two checked poses (clearance_thresholds), and the first segment, whose start
  is the robot itself, is measured exactly. DWB rejects a trajectory whose footprint touches a
  lethal or inscribed cell. If the robot is already nearer than radius + margin (a moving
  obstacle came to it), a rollout is admissible if it never gets nearer than it is now, so it
  can turn and leave rather than freeze.
- BaseObstacle: the inflation cost 252 exp(-cost_scaling_factor (d - radius)) of the least
  distance d along the rollout (0 beyond inflation_radius), times its scale.
- GoalDist and GoalAlign are DWB map-grid critics: costmap cells of a breadth-first wavefront
  from the global plan's end through free cells. Here they are the straight-line distances (in
  cells of dwa_resolution) from the rollout's end, and from a point forward_point_distance ahead
  of it, to the goal: without a map there is no wavefront, so the DWA is greedy and a U-shaped
  trap holds it (as any purely local method).
- PathDist and PathAlign have no input: there is no global path (no map, no planner; the
  agent has only its goal). Dropped; GoalDist and GoalAlign carry the goal alone. A speed term
  (max_vel_x - v) / max_vel_x (the velocity objective of Fox, Burgard and Thrun 1997) is added:
  without it the robot stood still facing an obstacle across its goal (see dwa_speed_scale).
- RotateToGoal: not used; goals here are positions (the world judges the axle within e_ref), and
  the robot holds still within reached_radius, like the NMPC methods. Oscillation: not used; the
  window itself (0.16 rad/s of change per 0.05 s step) limits flipping.
- The current twist is the previous command (the world applies each command exactly for one
  period; odometry's twist is not part of the controller's input). Rollouts hold the sampled
  (v, w) from the start (it is reachable within one period by construction).
- No admissible rollout: the command is (0, 0) (fallback "brake").

Diagnostics fill the NMPC's fields: solve_ms is the DWA's compute time, solver_success true,
solver_status "<admissible>/<sampled> admissible", min_predicted_h the chosen rollout's least
distance to a return minus (radius + margin) (>= 0 when admissible from a clear start).
The plan is the chosen rollout at the control period for sim_time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from robot_agent.controller import PHASE_IDLE, PHASE_NAVIGATING, PHASE_REACHED, Diagnostics, StepResult
from robot_agent.observation import Pose, Scan, checked_goal
from robot_agent.sampling import nearest_distances
from robot_agent.scan_barrier import scan_returns
from robot_agent.settings import ControllerSettings, DwaSettings

FALLBACK_BRAKE = "brake"
#: Bound on the float32 error of the checked poses' distances (coordinates within a few metres of
#: the robot): they are compared with this much slack, m.
FLOAT32_SLACK = 1e-6
LETHAL_COST = 252.0  # the costmap's highest non-lethal cost (INSCRIBED_INFLATED_OBSTACLE - 1)


@dataclass(frozen=True)
class DwaChoice:
    """One DWA decision."""

    command: tuple[float, float]  # (v, w), (0, 0) if nothing is admissible
    admissible: int  # rollouts that passed the clearance test
    sampled: int  # rollouts evaluated
    min_clearance: float  # least distance from the chosen rollout's poses to a return, capped at the
    # inflation radius (farther returns change nothing)
    keep: float  # the clearance the whole rollout keeps, m: radius + margin, or now's if nearer
    fallback: str  # "" or "brake"


def rollout_times(settings: DwaSettings) -> np.ndarray:
    """Times of the checked poses after the start, s: equal steps no longer than
    linear_granularity at top speed."""
    n = max(1, math.ceil(settings.dwa_max_vel_x * settings.dwa_sim_time / settings.dwa_linear_granularity - 1e-9))
    return settings.dwa_sim_time * np.arange(1, n + 1) / n


def sagittas(v: np.ndarray, w: np.ndarray, step: float) -> np.ndarray:
    """How far each rollout's arc between two checked poses bulges out of its chord, at most, m:
    (v / w)(1 - cos(w step / 2)) <= v |w| step^2 / 8."""
    return np.abs(v * w) * step * step / 8


def clearance_thresholds(v: np.ndarray, w: np.ndarray, step: float, keep: float) -> np.ndarray:
    """The distance from every return each rollout's checked poses (after the first segment) must
    keep so that the arcs between them keep `keep`, m: a chord of length c between two poses comes
    within sqrt(d^2 - (c/2)^2) of a point d from both ends, and the arc leaves its chord by its
    sagitta. A turn in place keeps `keep` itself."""
    return np.hypot(keep, np.abs(v) * step / 2) + sagittas(v, w, step)


def first_segment_clearance(first: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Least distance (n,) from the segments start -> first checked pose (first: (n, 2), the start
    at the origin) to the points `local` (M, 2), exactly (float64). The chord bound does not cover
    this segment: its start is only as far from the returns as the robot is now."""
    if len(local) == 0:
        return np.full(len(first), np.inf)
    length2 = np.einsum("ij,ij->i", first, first)[:, None]  # (n, 1)
    dot = first @ local.T  # (n, M)
    t = np.clip(np.divide(dot, length2, out=np.zeros_like(dot), where=length2 > 0), 0.0, 1.0)
    d2 = np.einsum("ij,ij->i", local, local)[None, :] - 2 * t * dot + t * t * length2
    return np.sqrt(np.maximum(d2, 0.0)).min(axis=1)


def unicycle_arcs(v: np.ndarray, w: np.ndarray, theta: float, times: np.ndarray) -> np.ndarray:
    """Exact poses (n, T, 3) relative to the start position (heading theta) for constant (v, w):
    the integral of (v cos, v sin) written with sinc so that w = 0 needs no special case."""
    dth = w[:, None] * times[None, :]  # (n, T)
    vt = v[:, None] * times[None, :]
    along = np.sinc(dth / (2 * np.pi))  # sin(dth/2) / (dth/2)
    chord = vt * along  # length of the chord from the start
    mid = theta + dth / 2  # the chord's direction
    return np.stack([chord * np.cos(mid), chord * np.sin(mid), theta + dth], axis=-1)


def inflation_cost(distance: np.ndarray, settings: DwaSettings) -> np.ndarray:
    """Nav2's inflation cost of a distance to the nearest obstacle, 0..252 (0 beyond the radius)."""
    r = settings.dwa_robot_radius
    cost = LETHAL_COST * np.exp(-settings.dwa_cost_scaling_factor * np.maximum(distance - r, 0.0))
    return np.where(distance > settings.dwa_inflation_radius, 0.0, cost)


def dynamic_window(settings: DwaSettings, twist: tuple[float, float], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The sampled (v, w) pairs, flattened (n,), reachable within dt from twist."""
    s = settings
    v0 = float(np.clip(twist[0], s.dwa_min_vel_x, s.dwa_max_vel_x))
    w0 = float(np.clip(twist[1], -s.dwa_max_vel_theta, s.dwa_max_vel_theta))
    v_lo, v_hi = max(s.dwa_min_vel_x, v0 - s.dwa_acc_lim_x * dt), min(s.dwa_max_vel_x, v0 + s.dwa_acc_lim_x * dt)
    w_lo = max(-s.dwa_max_vel_theta, w0 - s.dwa_acc_lim_theta * dt)
    w_hi = min(s.dwa_max_vel_theta, w0 + s.dwa_acc_lim_theta * dt)
    vs = np.linspace(v_lo, v_hi, s.dwa_vx_samples) if s.dwa_vx_samples > 1 else np.array([v_hi])
    ws = np.linspace(w_lo, w_hi, s.dwa_vtheta_samples) if s.dwa_vtheta_samples > 1 else np.array([w0])
    v, w = np.meshgrid(vs, ws, indexing="ij")
    return v.ravel(), w.ravel()


def choose(
    settings: DwaSettings,
    pose: tuple[float, float, float],
    twist: tuple[float, float],
    goal: tuple[float, float],
    returns: np.ndarray,
    dt: float,
) -> DwaChoice:
    """The DWA's decision for an axle pose, the current twist, a goal and the returns (M, 2),
    all in the odometry frame."""
    s = settings
    v, w = dynamic_window(s, twist, dt)
    times = rollout_times(s)
    arcs = unicycle_arcs(v, w, pose[2], times)  # (n, T, 3), positions relative to the robot
    keep = s.dwa_robot_radius + s.dwa_safety_margin
    threshold = clearance_thresholds(v, w, times[0], keep)

    # Distances beyond `limit` change neither admissibility nor cost: they are read as `limit`,
    # and each time step only looks at the returns within `limit` of its poses' bounding box.
    limit = max(s.dwa_inflation_radius, float(threshold.max()))
    local = np.asarray(returns, dtype=np.float64).reshape(-1, 2) - np.array(pose[:2])
    reach = s.dwa_max_vel_x * s.dwa_sim_time + limit
    local = local[np.einsum("ij,ij->i", local, local) <= reach * reach]
    least = np.full(len(v), limit)
    current = min(limit, float(np.sqrt(np.min(np.einsum("ij,ij->i", local, local))))) if len(local) else limit
    if len(local):
        for j in range(len(times)):
            poses = arcs[:, j, :2]
            gap = np.maximum(np.maximum(poses.min(axis=0) - local, local - poses.max(axis=0)), 0.0)
            near = local[np.einsum("ij,ij->i", gap, gap) <= limit * limit]
            if len(near):
                least = np.minimum(least, nearest_distances(poses, near))
    # from a clear start keep radius + margin; from nearer than that, never get nearer than now
    keep = min(keep, current)
    threshold = clearance_thresholds(v, w, times[0], keep)
    sagitta = sagittas(v, w, times[0])
    admissible = least >= threshold - FLOAT32_SLACK
    # returns farther from the start than every threshold leave the first segment to the chord bound
    start_reach = float(threshold.max())
    near_start = local[np.einsum("ij,ij->i", local, local) < start_reach * start_reach]
    candidates = np.flatnonzero(admissible)
    if len(near_start) and len(candidates):
        first = first_segment_clearance(arcs[candidates, 0, :2], near_start) - sagitta[candidates]
        admissible[candidates] = first >= keep - FLOAT32_SLACK
    n_ok = int(admissible.sum())
    if n_ok == 0:
        return DwaChoice((0.0, 0.0), 0, len(v), current, keep, FALLBACK_BRAKE)

    end = arcs[:, -1, :]
    to_goal = np.array(goal[:2]) - np.array(pose[:2])
    goal_dist = np.hypot(end[:, 0] - to_goal[0], end[:, 1] - to_goal[1]) / s.dwa_resolution
    forward = end[:, :2] + s.dwa_forward_point_distance * np.stack([np.cos(end[:, 2]), np.sin(end[:, 2])], axis=1)
    goal_align = np.hypot(forward[:, 0] - to_goal[0], forward[:, 1] - to_goal[1]) / s.dwa_resolution
    cost = (
        s.dwa_obstacle_scale * inflation_cost(least, s)
        + s.dwa_goal_dist_scale * goal_dist
        + s.dwa_goal_align_scale * goal_align
        + s.dwa_speed_scale * (s.dwa_max_vel_x - v) / s.dwa_max_vel_x
    )
    cost = np.where(admissible, cost, np.inf)
    best = int(np.argmin(cost))  # the first of equal costs: deterministic
    return DwaChoice((float(v[best]), float(w[best])), n_ok, len(v), float(least[best]), keep, "")


class DwaController:
    """The dwa method behind the Controller interface (robot_agent.methods). No barrier, nothing to
    learn: it moves from the first scan."""

    def __init__(self, settings: ControllerSettings | None = None, goal: tuple[float, ...] | None = None):
        self.settings = settings or ControllerSettings()
        self.goal: tuple[float, ...] | None = None
        self._reached = False
        self._step = 0
        self._twist = (0.0, 0.0)
        self.fallbacks = 0
        if goal is not None:
            self.set_goal(goal)

    def set_goal(self, goal: tuple[float, ...] | None) -> None:
        """(x, y) or (x, y, theta) in the odometry frame (the heading is not used); None stops."""
        goal = checked_goal(goal)
        if goal != self.goal:
            self.goal = goal
            self._reached = False

    def barrier_snapshot(self) -> None:
        """No learned barrier: None (the agent then publishes no nmpc/barrier)."""
        return None

    def learn(self) -> None:
        """Nothing to learn."""

    def close(self) -> None:
        """Nothing to release."""

    def step(self, scan: Scan, pose: Pose) -> StepResult:
        """One control step: the DWA's command for this scan and pose."""
        t_start = time.perf_counter()
        if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.theta)):
            raise ValueError(f"pose must be finite, got ({pose.x}, {pose.y}, {pose.theta})")
        s, dt = self.settings.dwa, self.settings.nmpc.dt
        goal_distance = math.hypot(pose.x - self.goal[0], pose.y - self.goal[1]) if self.goal else 0.0
        phase = self._phase(goal_distance)
        choice = None
        solve_ms = 0.0
        if phase == PHASE_NAVIGATING:
            t0 = time.perf_counter()
            returns, _ = scan_returns(scan, pose)
            choice = choose(s, (pose.x, pose.y, pose.theta), self._twist, self.goal[:2], returns, dt)
            solve_ms = 1000 * (time.perf_counter() - t0)
            command = choice.command
            if choice.fallback:
                self.fallbacks += 1
        else:
            command = (0.0, 0.0)
        v, w = (float(c) if math.isfinite(c) else 0.0 for c in command)
        self._twist = (v, w)
        n_plan = max(1, math.ceil(s.dwa_sim_time / dt - 1e-9))
        arcs = unicycle_arcs(np.array([v]), np.array([w]), pose.theta, dt * np.arange(n_plan + 1))[0]
        plan = arcs + np.array([pose.x, pose.y, 0.0])
        margin = s.dwa_robot_radius + s.dwa_safety_margin
        min_h = choice.min_clearance - margin if choice is not None and math.isfinite(choice.min_clearance) else 0.0
        diagnostics = Diagnostics(
            step=self._step,
            phase=phase,
            sample_ms=0.0,
            train_ms=0.0,
            solve_ms=solve_ms,
            step_ms=1000 * (time.perf_counter() - t_start),
            solver_status=f"{choice.admissible}/{choice.sampled} admissible" if choice else "",
            solver_success=choice is not None,
            solver_iterations=1 if choice else 0,
            barrier_loss=0.0,
            barrier_accuracy=0.0,
            false_safe_rate=0.0,
            false_safe_rate_near=0.0,
            barrier_trusted=False,
            barrier_age_s=0.0,
            min_predicted_h=float(min_h),
            max_slack=0.0,
            fallback=choice.fallback if choice else "",
            fallbacks_total=self.fallbacks,
            solver_failures_total=0,
            goal_distance_m=goal_distance,
        )
        self._step += 1
        return StepResult(command=(v, w), plan=plan, diagnostics=diagnostics)

    def _phase(self, goal_distance: float) -> str:
        if self.goal is None:
            return PHASE_IDLE
        if self._reached and goal_distance > self.settings.nmpc.e_ref:
            self._reached = False  # pushed away: go back
        if goal_distance <= self.settings.reached_radius:
            self._reached = True
        return PHASE_REACHED if self._reached else PHASE_NAVIGATING
