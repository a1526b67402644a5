"""Where the NMPC sends the robot's look-ahead point this step: the reference and its heading weight.

The target is the goal, or the local planner's subgoal while that is not the goal itself. Then:
- the target is shifted by the look-ahead distance a along the heading it will have, because the
  world judges the AXLE centre while the NMPC controls p = axle + a (cos th, sin th);
- near the goal the heading is pulled onto the goal's bearing (or its opposite, to back in), since
  p's cost alone barely pays for the turn when the goal is beside or behind the robot;
- the right-hand rule: while the straight path is blocked in the barrier the reference is rotated
  clockwise about the robot, so robots meeting head on pass on the right with no communication;
- a robot standing still for stall_backup_s with no moving track near backs up (Nav2's BackUp
  recovery), plans afresh and for TURN_S faces its subgoal before it drives on.
The paper has none of these: detour_angle = goal_align_weight = stall_backup_s = 0 turns them off.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from robot_agent.local_planner import LocalPlanner
from robot_agent.nmpc_model import BarrierModel, value_and_gradient
from robot_agent.settings import ControllerSettings

BACKUP_MAX_S = 2.0  # a back-up ends after this long at the latest
STILL_M = 0.03  # an axle that stayed within this of where it was counts as standing still
BOXED_M = 0.3  # an axle that stayed within this of where it was for BOXED_STALLS stall times is stuck too
BOXED_STALLS = 3  # that is, 9 s at stall_backup_s 3
BACKED_UP_M = 0.05  # a back-up ends once the axle is this near the back-up's reference
TURN_S = 2.0  # after a back-up, the reference faces the target for this long, s
TURN_WEIGHT = 1.0  # the heading weight of that reference
GRADIENT_STEP_M = 0.02  # half the step of the barrier slope a back-up follows (central differences)


class ReferenceShaper:
    """The reference of one robot's NMPC, with the state its rules keep across steps."""

    def __init__(self, settings: ControllerSettings, model: BarrierModel, planner: LocalPlanner | None):
        self.settings = settings
        self.model = model
        self.planner = planner
        self.detour = 0.0  # 0..1, share of detour_angle applied now
        self.backups = 0
        self._axle_history: deque[tuple[float, float, float]] = deque()  # (t, x, y) while navigating
        self._backup: tuple[float, np.ndarray] | None = None  # (until t, reference) while backing up
        self._turn_until = -math.inf  # after a back-up, the reference faces the target until this time

    def reset(self) -> None:
        """A new goal: forget the stall history and any back-up under way."""
        self._axle_history.clear()
        self._backup = None

    def shape(self, t: float, axle, state, params, goal, subgoal, goal_distance: float, tracks):
        """(reference for the look-ahead point, heading weight) for this navigating step."""
        target = heading_point(goal, subgoal)
        reference, heading_weight = self.reference(axle, goal, target)
        if t < self._turn_until and len(target) == 2:
            reference, heading_weight = self._facing(axle, target), TURN_WEIGHT
        reference = self._detour(reference, state, params, goal_distance, planned=target is not goal)
        backup = self._stall_backup(t, axle, state, params, goal, tracks)
        if backup is not None:
            return backup, 0.0
        return reference, heading_weight

    def reference(self, axle, goal, target=None) -> tuple[np.ndarray, float]:
        """The target (default the goal) shifted by a along the heading it will have. A subgoal
        (2 values) carries no heading; a goal without one, near enough, the heading facing it."""
        target = goal if target is None else target
        theta = float(axle[2])
        a = self.settings.nmpc.lookahead
        if len(target) == 3:
            goal_theta = theta + math.remainder(target[2] - theta, 2 * math.pi)
            weight = self.settings.nmpc.q_weights[2]
        else:
            goal_theta, weight = self._goal_alignment(axle, goal, target)
        point = [target[0] + a * math.cos(goal_theta), target[1] + a * math.sin(goal_theta), goal_theta]
        return np.array(point), weight

    def _facing(self, axle, target) -> np.ndarray:
        """The reference at the target with the heading that faces it from the axle. After a back-up
        the robot turns toward its subgoal before it drives: without it, it drove back onto the
        heading it had backed out on, into the same corner (a door post's end, robust doorway/000/p0
        with optimizer "lm", ideal; a triangle in random_field_dense/000/p0 under tb3_burger)."""
        bearing = math.atan2(target[1] - axle[1], target[0] - axle[0])
        return self.reference(axle, None, (target[0], target[1], bearing))[0]  # a heading: no goal needed

    def _goal_alignment(self, axle, goal, target) -> tuple[float, float]:
        """(heading, weight) turning the robot's axis onto the goal when it is near (e_ref <
        distance <= goal_align_radius) and the target is the goal itself; else (theta, 0)."""
        s, theta = self.settings, float(axle[2])
        goal_distance = math.hypot(target[0] - axle[0], target[1] - axle[1])
        near = s.nmpc.e_ref < goal_distance <= s.goal_align_radius
        if s.goal_align_weight <= 0 or not near or goal is None or tuple(target[:2]) != tuple(goal[:2]):
            return theta, 0.0
        bearing = math.atan2(target[1] - axle[1], target[0] - axle[0])
        error = math.remainder(bearing - theta, 2 * math.pi)
        if s.nmpc.allow_reverse and abs(error) > math.pi / 2:
            error = math.remainder(error + math.pi, 2 * math.pi)
        return theta + error, s.goal_align_weight

    def _detour(self, reference, state, params, goal_distance: float, planned: bool) -> np.ndarray:
        """The right-hand rule: rotate the reference clockwise about the robot while the straight
        path to it is blocked in the barrier. A subgoal from the planner is already the way around
        (rotating it aimed the robot at the obstacle's corner), so only the straight line counts."""
        s = self.settings
        if s.detour_angle <= 0 or params is None:
            return reference
        to_goal = reference[:2] - state[:2]
        distance = float(np.hypot(*to_goal))
        blocked = 0.0
        if distance > 1e-6 and goal_distance > 2 * s.nmpc.e_ref and not (planned and self.planner is not None):
            reach = min(distance, s.detour_probe)
            probes = state[:2] + np.outer(np.linspace(0.1, 1.0, 8) * reach, to_goal / distance)
            h = np.asarray(self.model.evaluate(params, probes))
            blocked = float(np.clip((s.detour_h_on - float(np.min(h))) / s.detour_h_on, 0.0, 1.0))
        self.detour = max(blocked, self.detour - s.detour_release)
        if self.detour <= 0.0:
            return reference
        angle = -s.detour_angle * self.detour  # clockwise: pass on the right
        c, si = math.cos(angle), math.sin(angle)
        rotated = state[:2] + np.array([c * to_goal[0] - si * to_goal[1], si * to_goal[0] + c * to_goal[1]])
        return np.array([rotated[0], rotated[1], reference[2]])

    def _stall_backup(self, t: float, axle, state, params, goal, tracks) -> np.ndarray | None:
        """The reference behind the robot while it backs out of a static local minimum, else None."""
        s = self.settings
        if s.stall_backup_s <= 0 or params is None:
            return None
        if self._backup is not None:
            return self._backing_up(t, axle)
        if not self._stuck(t, axle) or tracks:
            return None
        back = axle[:2] + s.stall_backup_distance * self._away(axle, state, params)
        reference, _ = self.reference(axle, goal, (float(back[0]), float(back[1])))  # heading kept
        self._backup = (t + BACKUP_MAX_S, reference)
        self.backups += 1
        return reference

    def _stuck(self, t: float, axle) -> bool:
        """Whether the axle stood still (within STILL_M) for the last stall_backup_s, or stayed
        within BOXED_M for BOXED_STALLS times that: a robot swinging 0.2 m between a reverse and a
        forward plan at a door post's end never stood still (robust doorway/000/p2, ideal)."""
        s, history = self.settings, self._axle_history
        history.append((t, float(axle[0]), float(axle[1])))
        while history and history[0][0] < t - BOXED_STALLS * s.stall_backup_s - 1e-9:
            history.popleft()
        if t - history[0][0] < s.stall_backup_s - 1e-9:
            return False
        recent = [p for p in history if p[0] >= t - s.stall_backup_s - 1e-9]
        if max(math.dist(recent[0][1:], p[1:]) for p in recent) <= STILL_M:
            return True
        boxed = t - history[0][0] >= BOXED_STALLS * s.stall_backup_s - 1e-9
        return boxed and max(math.dist(history[0][1:], p[1:]) for p in history) <= BOXED_M

    def _away(self, axle, state, params) -> np.ndarray:
        """The unit direction a back-up goes: up the barrier's slope at the look-ahead point (away
        from what it is pressed against), or straight back where the barrier is flat. Straight back
        was blocked by the door post behind a robot stuck at its corner (doorway/001/p0)."""
        slope = value_and_gradient(self.model, params, state[None, :2], GRADIENT_STEP_M)[1][0]
        norm = float(np.hypot(*slope))
        if norm > 1e-3:
            return slope / norm
        theta = float(axle[2])
        return -np.array([math.cos(theta), math.sin(theta)])

    def _backing_up(self, t: float, axle) -> np.ndarray | None:
        """The back-up's reference until it ends; then the robot plans afresh (detour and planner reset)."""
        until, reference = self._backup
        if t < until and math.dist(axle[:2], reference[:2]) > BACKED_UP_M:
            return reference
        self._backup = None
        self._turn_until = t + TURN_S
        self._axle_history.clear()
        self.detour = 0.0
        if self.planner is not None:
            self.planner.reset()
        return None


def heading_point(goal: tuple[float, ...], subgoal: tuple[float, float] | None) -> tuple[float, ...]:
    """The goal, or the local planner's subgoal while that is not the goal itself."""
    if subgoal is None or math.dist(subgoal, goal[:2]) < 1e-6:
        return goal
    return subgoal


def position_scale(settings: ControllerSettings, goal_distance: float) -> float:
    """The position weights' gain near the goal: (goal_gain_radius / distance)^2 within 1..goal_gain_max."""
    if settings.goal_gain_radius <= 0:
        return 1.0
    return float(np.clip((settings.goal_gain_radius / max(goal_distance, 1e-6)) ** 2, 1.0, settings.goal_gain_max))
