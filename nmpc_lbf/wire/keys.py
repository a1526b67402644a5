"""Zenoh key expressions of DESIGN section 3 and the message type carried on each.

Keys follow the zenoh-bridge-ros2dds mapping of ROS 2 topic names: `/tb3_1/scan` is `tb3_1/scan`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

CLOCK = "clock"
TF = "tf"
WORLD_MARKERS = "world/markers"
WORLD_EVENTS = "world/events"
WORLD_SERVER_TOKEN = "world/server"

ROBOT_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

# suffix under <robot>/ -> ROS 2 type
ROBOT_TOPIC_TYPES = {
    "scan": "sensor_msgs/msg/LaserScan",
    "odom": "nav_msgs/msg/Odometry",
    "cmd_vel": "geometry_msgs/msg/TwistStamped",
    "goal_pose": "geometry_msgs/msg/PoseStamped",
    "ground_truth": "nav_msgs/msg/Odometry",
    "nmpc/plan": "nav_msgs/msg/Path",
    "nmpc/diagnostics": "nmpc_lbf_msgs/msg/NmpcDiagnostics",
    "nmpc/barrier": "nmpc_lbf_msgs/msg/BarrierWeights",
    "nmpc/subgoal": "geometry_msgs/msg/PointStamped",
    "nmpc/local_path": "nav_msgs/msg/Path",
}

GLOBAL_TOPIC_TYPES = {
    CLOCK: "rosgraph_msgs/msg/Clock",
    TF: "tf2_msgs/msg/TFMessage",
    WORLD_MARKERS: "visualization_msgs/msg/MarkerArray",
    WORLD_EVENTS: "nmpc_lbf_msgs/msg/WorldEvent",
}


@dataclass(frozen=True)
class RobotKeys:
    """Every key of one robot; the agent of `name` touches only these and `clock`."""

    name: str

    def __post_init__(self) -> None:
        if not ROBOT_NAME.match(self.name):
            raise ValueError(
                f"robot name {self.name!r} is not a valid ROS 2 name (a letter, then letters, digits or underscores)"
            )

    @property
    def prefix(self) -> str:
        return self.name + "/"

    @property
    def scan(self) -> str:
        return f"{self.name}/scan"

    @property
    def odom(self) -> str:
        return f"{self.name}/odom"

    @property
    def cmd_vel(self) -> str:
        return f"{self.name}/cmd_vel"

    @property
    def goal_pose(self) -> str:
        return f"{self.name}/goal_pose"

    @property
    def ground_truth(self) -> str:
        return f"{self.name}/ground_truth"

    @property
    def plan(self) -> str:
        return f"{self.name}/nmpc/plan"

    @property
    def diagnostics(self) -> str:
        return f"{self.name}/nmpc/diagnostics"

    @property
    def barrier(self) -> str:
        return f"{self.name}/nmpc/barrier"

    @property
    def subgoal(self) -> str:
        """Where the agent's local planner sends the NMPC now."""
        return f"{self.name}/nmpc/subgoal"

    @property
    def local_path(self) -> str:
        """The agent's local planner's path, robot first."""
        return f"{self.name}/nmpc/local_path"

    @property
    def agent_token(self) -> str:
        """Liveliness token the robot's agent declares while it runs."""
        return f"{self.name}/agent"


def type_of_key(key: str) -> str | None:
    """The ROS 2 type carried on `key`, or None for a key outside the contract."""
    if key in GLOBAL_TOPIC_TYPES:
        return GLOBAL_TOPIC_TYPES[key]
    robot, _, suffix = key.partition("/")
    if robot and ROBOT_NAME.match(robot) and robot != "world":
        return ROBOT_TOPIC_TYPES.get(suffix)
    return None


def robot_of_key(key: str) -> str | None:
    """The robot a per-robot key belongs to (`tb3_1/scan` -> `tb3_1`), else None."""
    if key in GLOBAL_TOPIC_TYPES or type_of_key(key) is None:
        return None
    return key.partition("/")[0]
