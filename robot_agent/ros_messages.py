"""ROS 2 messages the agent reads and publishes, as rosbags typestore objects; no transport.

Decode with nmpc_lbf.wire.codec, then validate here: `scan_from_msg`, `pose_from_odom` and
`goal_from_pose_stamped` raise BadInput (saying why) for an invalid stamp, a position that is not
finite, a quaternion that is not a rotation, inconsistent scan geometry, negative ranges, or a
scan of mostly NaN rays. The builders never put a non-finite command on the wire (`safe_command`
replaces it by (0, 0)). Every header is in the robot's odometry frame `<robot>/odom` (REP 105
with the robot's prefix; `odom_frame`), cmd_vel's in `<robot>/base_footprint`; a stamp key is
the answered observation's stamp in ns (nmpc_lbf.wire.codec.stamp_key).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nmpc_lbf.wire.codec import default_msg, header, msg_class, seconds_from_stamp
from robot_agent.observation import Pose, Scan

LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
TWIST = "geometry_msgs/msg/Twist"
CMD_VEL_TYPES = {"twist_stamped": TWIST_STAMPED, "twist": TWIST}
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
PATH = "nav_msgs/msg/Path"
DIAGNOSTICS = "nmpc_lbf_msgs/msg/NmpcDiagnostics"
BARRIER = "nmpc_lbf_msgs/msg/BarrierWeights"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
MARKER = "visualization_msgs/msg/Marker"

MAX_NAN_FRACTION = 0.5  # a scan with more NaN rays than this is unusable (scan_from_msg)
PLAN_FRAME = "odom"  # the plan and the barrier are in the odometry frame, where the agent lives


def odom_frame(robot: str) -> str:
    """The robot's odometry frame as REP 105 names it with the robot's prefix: `tb3_1/odom`."""
    return f"{robot}/{PLAN_FRAME}"


# ---- decoding and validation -------------------------------------------------------------------


class BadInput(ValueError):
    """An input message that is not usable; the message says why."""


def _finite(*values: float) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def check_stamp(stamp) -> None:
    if stamp.sec < 0 or not 0 <= stamp.nanosec < 1_000_000_000:
        raise BadInput(f"invalid stamp {stamp.sec}.{stamp.nanosec}")


def yaw_from_quaternion(q) -> float:
    """Heading of a (possibly unnormalized) quaternion, about z: atan2 of the rotated x axis."""
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if not math.isfinite(norm) or norm < 1e-9:
        raise BadInput(f"orientation is not a rotation (|q| = {norm})")
    x, y, z, w = q.x / norm, q.y / norm, q.z / norm, q.w / norm
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def scan_from_msg(msg) -> Scan:
    """A validated Scan from a LaserScan; BadInput if its geometry or ranges are unusable.

    REP-117: +inf (no return) and -inf (too close) are valid; NaN (a failed measurement) is kept
    and every consumer skips that ray (sampling, planner, tracker), as the README says, since some
    drivers report a few NaN rays in every scan. A scan with more than MAX_NAN_FRACTION of NaN
    rays is a failed sensor: unusable, because the skipped rays would read as unseen, not free.
    """
    check_stamp(msg.header.stamp)
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    if ranges.ndim != 1 or ranges.size == 0:
        raise BadInput("scan has no ranges")
    nan = int(np.isnan(ranges).sum())
    if nan > MAX_NAN_FRACTION * ranges.size:
        raise BadInput(f"scan has {nan} NaN ranges of {ranges.size} (over {MAX_NAN_FRACTION:.0%}): a failed sensor")
    if not _finite(msg.angle_min, msg.angle_max, msg.angle_increment, msg.range_min, msg.range_max):
        raise BadInput("scan geometry is not finite")
    if msg.angle_increment == 0 or not 0 <= msg.range_min < msg.range_max:
        raise BadInput(
            f"scan geometry is inconsistent (increment {msg.angle_increment}, range {msg.range_min}..{msg.range_max})"
        )
    rays = (msg.angle_max - msg.angle_min) / msg.angle_increment + 1
    if abs(rays - ranges.size) > 1.01:
        raise BadInput(f"scan has {ranges.size} ranges but its angles span {rays:.1f} rays")
    if (ranges[np.isfinite(ranges)] < 0).any():
        raise BadInput("scan has negative ranges")
    return Scan(
        ranges=ranges,
        angle_min=float(msg.angle_min),
        angle_increment=float(msg.angle_increment),
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        stamp=seconds_from_stamp(msg.header.stamp),
        scan_time=float(msg.scan_time) if math.isfinite(msg.scan_time) and msg.scan_time > 0 else 0.0,
    )


def pose_from_odom(msg) -> Pose:
    """The axle pose (x, y, yaw) of an Odometry; BadInput if it is not finite."""
    check_stamp(msg.header.stamp)
    position = msg.pose.pose.position
    if not _finite(position.x, position.y):
        raise BadInput(f"odometry position is not finite ({position.x}, {position.y})")
    theta = yaw_from_quaternion(msg.pose.pose.orientation)
    return Pose(float(position.x), float(position.y), theta, seconds_from_stamp(msg.header.stamp))


def goal_from_pose_stamped(msg) -> tuple[float, float, float]:
    """(x, y, theta) of a PoseStamped goal (Nav2 style: the heading is part of the goal)."""
    position = msg.pose.position
    if not _finite(position.x, position.y):
        raise BadInput(f"goal position is not finite ({position.x}, {position.y})")
    return float(position.x), float(position.y), yaw_from_quaternion(msg.pose.orientation)


# ---- message building ------------------------------------------------------------------------


def _time(key: int):
    return msg_class("builtin_interfaces/msg/Time")(sec=key // 1_000_000_000, nanosec=key % 1_000_000_000)


def _header(key: int, frame_id: str):
    return msg_class("std_msgs/msg/Header")(stamp=_time(key), frame_id=frame_id)


def safe_command(command) -> tuple[float, float]:
    """The command itself if both values are finite, else (0, 0)."""
    try:
        v, w = (float(c) for c in command)
    except (TypeError, ValueError):
        return 0.0, 0.0
    return (v, w) if _finite(v, w) else (0.0, 0.0)


def cmd_vel_msg(robot: str, key: int, command: tuple[float, float]):
    v, w = safe_command(command)
    vec = msg_class("geometry_msgs/msg/Vector3")
    twist = msg_class("geometry_msgs/msg/Twist")(linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=w))
    return msg_class(TWIST_STAMPED)(header=_header(key, f"{robot}/base_footprint"), twist=twist)


def _pose_stamped(t: float, x: float, y: float, theta: float, frame: str = PLAN_FRAME):
    point = msg_class("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0)
    quat = msg_class("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))
    return msg_class(POSE_STAMPED)(
        header=header(t, frame), pose=msg_class("geometry_msgs/msg/Pose")(position=point, orientation=quat)
    )


def plan_msg(key: int, plan: np.ndarray, dt: float, frame: str = PLAN_FRAME):
    """The predicted poses as a Path in `frame`, pose i stamped i * dt after the observation."""
    t0 = key * 1e-9
    rows = np.asarray(plan, dtype=np.float64).reshape(-1, 3)
    rows = rows[np.isfinite(rows).all(axis=1)]
    poses = [_pose_stamped(t0 + i * dt, *row, frame) for i, row in enumerate(rows)]
    return msg_class(PATH)(header=_header(key, frame), poses=poses)


def subgoal_msg(key: int, subgoal, frame: str = PLAN_FRAME) -> object:
    """The local planner's subgoal (x, y) as a PointStamped in the odometry frame."""
    x, y = (float(v) for v in subgoal)
    point = msg_class("geometry_msgs/msg/Point")(x=x, y=y, z=0.0)
    return msg_class(POINT_STAMPED)(header=_header(key, frame), point=point)


def local_path_msg(key: int, path, frame: str = PLAN_FRAME) -> object:
    """The local planner's path (N, 2) as a Path, every pose stamped with the observation, headings
    along the path."""
    rows = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    rows = rows[np.isfinite(rows).all(axis=1)]
    headings = np.arctan2(*np.diff(rows, axis=0).T[::-1]) if len(rows) > 1 else np.zeros(0)
    headings = np.append(headings, headings[-1] if len(headings) else 0.0)
    t0 = key * 1e-9
    poses = [_pose_stamped(t0, x, y, th, frame) for (x, y), th in zip(rows, headings)]
    return msg_class(PATH)(header=_header(key, frame), poses=poses)


def tracks_msg(key: int, tracks, frame: str = PLAN_FRAME, lifetime_s: float = 0.5) -> object:
    """The tracked moving obstacles as a MarkerArray: a DELETEALL first (tracks that ended vanish),
    then per track a cylinder (ns "tracks", id = track id, its radius) and an arrow from its centre
    to where it will be in 1 s (ns "velocities"). Each marker expires after lifetime_s."""
    stamp = _header(key, frame)
    lifetime = msg_class("builtin_interfaces/msg/Duration")(sec=0, nanosec=int(lifetime_s * 1e9))
    point = msg_class("geometry_msgs/msg/Point")
    vector = msg_class("geometry_msgs/msg/Vector3")
    color = msg_class("std_msgs/msg/ColorRGBA")(r=1.0, g=0.5, b=0.0, a=0.7)
    markers = [default_msg(MARKER, header=stamp, action=3)]
    for track in tracks:
        (x, y), (vx, vy), r = track.position, track.velocity, float(track.radius)
        if not all(math.isfinite(float(v)) for v in (x, y, vx, vy, r)):
            continue
        common = dict(header=stamp, id=int(track.ident), action=0, color=color, lifetime=lifetime)
        pose = _pose_stamped(0.0, x, y, 0.0).pose
        markers.append(
            default_msg(MARKER, ns="tracks", type=3, pose=pose, scale=vector(x=2 * r, y=2 * r, z=0.3), **common)
        )
        ends = [point(x=float(x), y=float(y), z=0.3), point(x=float(x + vx), y=float(y + vy), z=0.3)]
        arrow = vector(x=0.03, y=0.06, z=0.0)
        markers.append(default_msg(MARKER, ns="velocities", type=0, points=ends, scale=arrow, **common))
    return msg_class(MARKER_ARRAY)(markers=markers)


def diagnostics_msg(key: int, diagnostics, frame: str = PLAN_FRAME, cpu_ms: float = 0.0) -> object:
    """The controller's diagnostics (non-finite values as 0) and the node's cpu_ms of the last cycle."""
    # its fields are flat scalars: a shallow copy (dataclasses.asdict deep-copies each, 3x the time)
    fields = {field.name: getattr(diagnostics, field.name) for field in dataclasses.fields(diagnostics)}
    fields["cpu_ms"] = cpu_ms
    for name, value in fields.items():
        if isinstance(value, float) and not math.isfinite(value):
            fields[name] = 0.0
    return default_msg(DIAGNOSTICS, header=_header(key, frame), **fields)


def barrier_msg(snapshot, frame: str = PLAN_FRAME) -> object:
    return msg_class(BARRIER)(
        header=header(max(0.0, float(snapshot.stamp)), frame),
        layer_sizes=np.asarray(snapshot.layer_sizes, dtype=np.uint32),
        weights=np.asarray(snapshot.weights, dtype=np.float32).ravel(),
        input_offset=np.asarray(snapshot.input_offset, dtype=np.float64).ravel(),
        input_scale=float(snapshot.input_scale),
        activation="tanh",
    )
