"""What one control step of the agent sees: its own LiDAR scan and its odometry pose. No ROS types here."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scan:
    """A planar LiDAR scan in the robot's frame (REP-117: +inf = no return, -inf = too close).

    Ray i points at angle_min + i * angle_increment from the robot's heading, counter-clockwise.
    """

    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    stamp: float  # seconds (simulation time), the observation's header stamp
    scan_time: float = 0.0  # s between two scans, as the LaserScan says (0: not given)

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))


@dataclass(frozen=True)
class Pose:
    """The robot's pose from odometry: axle centre (x, y) in metres and heading theta in radians."""

    x: float
    y: float
    theta: float
    stamp: float = 0.0


def sensor_pose(pose: Pose, offset: float) -> Pose:
    """The LiDAR's pose when the axle is at `pose` and the LiDAR sits `offset` m ahead of it."""
    if not offset:
        return pose
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    return Pose(pose.x + offset * c, pose.y + offset * s, pose.theta, pose.stamp)


def checked_goal(goal) -> tuple[float, ...] | None:
    """A goal as (x, y) or (x, y, theta) floats, None kept; ValueError for anything else."""
    if goal is None:
        return None
    goal = tuple(float(g) for g in goal)
    if len(goal) not in (2, 3) or not all(math.isfinite(g) for g in goal):
        raise ValueError(f"goal must be 2 or 3 finite numbers (x, y[, theta]), got {goal}")
    return goal
