"""`nmpc-lbf agent --robot NAME --goal X Y [THETA] [--method NAME]`: one robot's control loop over Zenoh.

A thin shell around a controller of robot_agent.methods (`--method`, default nmpc_lbf: the
NMPC-LBF `robot_agent.controller.Controller`). It sees only its own robot:

    subscribes  <robot>/scan, <robot>/odom, <robot>/goal_pose, clock (every key under
                `--key-prefix NS/` if given, as a zenoh-bridge-ros2dds namespace maps topics)
    publishes   <robot>/cmd_vel (TwistStamped, header.stamp = the scan stamp it answers; or with
                --cmd-vel-type twist a plain Twist, as a TurtleBot3 base on ROS 2 Humble takes),
                <robot>/nmpc/plan (Path), <robot>/nmpc/diagnostics, <robot>/nmpc/barrier (~1 Hz,
                only for methods with a learned barrier: nmpc_lbf and paper), <robot>/nmpc/subgoal
                (PointStamped) and <robot>/nmpc/local_path (Path), only for controllers with a
                local planner (StepResult.subgoal not None)
    declares    the liveliness token <robot>/agent, once the solver is built ("agent ready")

Every header it publishes is in the robot's odometry frame `<robot>/odom` (REP 105 with the
robot's prefix; cmd_vel in `<robot>/base_footprint`).

Decisions:
- Zenoh callbacks only decode, validate and file the message; the control step runs on one
  worker thread, always on the NEWEST complete observation; older pending observations are
  dropped. An observation is a scan and the odometry nearest to it in stamp (ObservationPairer):
  in simulation both carry the step's stamp and a scan waits for exactly that odometry; a real
  robot stamps them apart (scan about 5 Hz, odometry about 30 Hz), so a scan takes the nearest of
  the recent odometries once one stamped after it is in. A scan whose nearest odometry is more
  than `--pair-tolerance` (0.1 s) away is skipped with a rate-limited warning, not used: at
  2.84 rad/s a 0.1 s older heading already turns a return 3 m away by 0.85 m.
  After the command (and the plan and diagnostics) is out, the same thread runs
  `controller.learn()`: the barrier update is off the latency path.
- Each observation stamp is answered at most once: the world's re-publications of a step it is
  waiting for, and anything older than the last answer, are skipped. If the clock jumps back by
  more than `restart_jump_s` (a new world), the agent forgets its last answer and starts over.
- A payload over its key's size limit (nmpc_lbf.wire.limits, `--size-limit`) is dropped before
  it is copied or decoded. Garbage (undecodable bytes, a scan of mostly NaN ranges, NaN poses,
  inconsistent scan geometry) and stale observations (older than `stale_after_s` of simulation time behind
  `clock`) are logged, rate limited, and skipped. A controller exception answers that
  observation with (0, 0) (brake).
  A command is always finite: anything else is replaced by (0, 0) before it is published.
- SIGINT/SIGTERM: stop the worker, publish (0, 0) answering the newest observation seen,
  undeclare the token, close the session, exit 0.
"""

from __future__ import annotations

import os

# One thread per agent, before numpy or torch load their thread pools (N agents share 2 cores).
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import bisect  # noqa: E402
import dataclasses  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402

from nmpc_lbf.arguments import positive  # noqa: E402
from nmpc_lbf.processes import freeze_heap, stop_event_on_signals  # noqa: E402
from nmpc_lbf.wire.codec import (  # noqa: E402
    decode,
    default_msg,
    encode,
    header,
    msg_class,
    seconds_from_stamp,
    stamp_key,
)
from nmpc_lbf.wire.keys import GlobalKeys, RobotKeys, add_key_prefix_argument, key_prefix  # noqa: E402
from nmpc_lbf.wire.limits import SizeLimit, SizeLimitError, add_size_limit_argument, parse_size_limits  # noqa: E402
from nmpc_lbf.wire.session import (  # noqa: E402
    DEFAULT_ENDPOINT,
    add_config_argument,
    declare_publisher,
    endpoint_of,
    open_session,
)
from robot_agent.observation import Pose, Scan  # noqa: E402

log = logging.getLogger("agent")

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


@dataclass(frozen=True)
class NodeSettings:
    """How the agent shell around the controller behaves (not the controller itself)."""

    robot: str
    goal: tuple[float, ...] | None = None  # x y [theta] in the odometry frame
    connect: str = DEFAULT_ENDPOINT
    config: str | None = None  # Zenoh client config file (identity, TLS)
    stale_after_s: float = 0.5
    """An observation this much simulation time older than the newest `clock` is skipped (the
    world's realtime watchdog would drop its answer anyway)."""
    restart_jump_s: float = 1.0
    """A clock jump backwards by more than this means a new world: forget the last answer."""
    barrier_period_s: float = 1.0
    """Simulation time between `nmpc/barrier` messages."""
    warn_period_s: float = 5.0
    """Wall time between two log lines about the same kind of bad input."""
    pending_slots: int = 8
    """Unpaired scans kept while waiting for their odometry."""
    odom_slots: int = 32
    """Recent odometries kept to pair scans with (about 1 s of a TurtleBot3's 30 Hz odometry)."""
    pair_tolerance_s: float = 0.1
    """A scan whose nearest odometry is farther than this in stamp is skipped (with a warning)."""
    key_prefix: str = ""
    """Every key under `key_prefix/` (a zenoh-bridge-ros2dds namespace); "" for none."""
    cmd_vel_type: str = "twist_stamped"
    """What `<robot>/cmd_vel` carries: "twist_stamped" or "twist" (a key of CMD_VEL_TYPES)."""
    size_limits: tuple[tuple[str, int], ...] = ()
    """Overrides of nmpc_lbf.wire.limits.DEFAULT_LIMITS: larger payloads are dropped undecoded."""


# ---- decoding and validation (transport-free) --------------------------------------------------


class BadInput(ValueError):
    """An input message that is not usable; the message says why."""


def _finite(*values: float) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def _check_stamp(stamp) -> None:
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
    _check_stamp(msg.header.stamp)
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
    )


def pose_from_odom(msg) -> Pose:
    """The axle pose (x, y, yaw) of an Odometry; BadInput if it is not finite."""
    _check_stamp(msg.header.stamp)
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
    fields = dict(dataclasses.asdict(diagnostics), cpu_ms=cpu_ms)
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


# ---- pairing and freshness (transport-free) --------------------------------------------------


class Throttled:
    """Log a warning at most once per `period` s for each kind of problem, counting the rest."""

    def __init__(self, period: float, logger: logging.Logger = log):
        self.period = period
        self.logger = logger
        self.last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}
        self.lock = threading.Lock()

    def __call__(self, kind: str, message: str, *args) -> None:
        now = time.monotonic()
        with self.lock:
            if now - self.last.get(kind, -math.inf) < self.period:
                self.suppressed[kind] = self.suppressed.get(kind, 0) + 1
                return
            self.last[kind] = now
            skipped = self.suppressed.pop(kind, 0)
        suffix = f" ({skipped} more like it suppressed)" if skipped else ""
        self.logger.warning(message + suffix, *args)


class ObservationPairer:
    """Pairs each scan with the odometry nearest in stamp; hands out only the newest unanswered pair.

    Simulation stamps a step's scan and odometry equally, and a scan waits for the odometry of its
    own stamp (lockstep behaves exactly as with pairing by equal stamps). A real robot stamps them
    apart: a scan is paired with the nearest of the last `odom_slots` odometries as soon as one
    stamped at or after it is in (odometry comes in stamp order: nothing nearer can follow). If
    that nearest is more than `tolerance_s` away, the scan is skipped and `on_far(scan_key,
    odom_key)` told. The pair's pose keeps its own stamp; the pair's key is the scan's.

    Thread-safe: Zenoh callbacks call add_scan/add_odom, the worker calls wait_newest.
    """

    def __init__(
        self,
        slots: int = 8,
        odom_slots: int = 32,
        tolerance_s: float = 0.1,
        on_far: Callable[[int, int], None] | None = None,
    ):
        self.slots = slots
        self.odom_slots = odom_slots
        self.tolerance = round(tolerance_s * 1e9)  # ns, as the stamp keys
        self.on_far = on_far
        self.cond = threading.Condition()
        self.scans: dict[int, Scan] = {}  # waiting for their odometry
        self.odoms: list[tuple[int, Pose]] = []  # the recent odometries, ascending stamps
        self.ready: tuple[int, Scan, Pose] | None = None
        self.answered = -1  # stamp key of the newest observation handed out
        self.newest_seen = -1  # stamp key of the newest scan or odom received
        self.far = 0  # scans skipped: no odometry within the tolerance
        self.closed = False

    def add_scan(self, key: int, scan: Scan) -> bool:
        """False if the scan is a duplicate or older than the last answered one."""
        with self.cond:
            self.newest_seen = max(self.newest_seen, key)
            if self._done(key) or key in self.scans:
                return False
            self.scans[key] = scan
            while len(self.scans) > self.slots:
                del self.scans[min(self.scans)]
            self._pair()
            return True

    def add_odom(self, key: int, pose: Pose) -> bool:
        """False if the odometry is a duplicate (or, with nothing kept, older than the last answer)."""
        with self.cond:
            self.newest_seen = max(self.newest_seen, key)
            i = bisect.bisect_left(self.odoms, key, key=lambda item: item[0])
            if (i < len(self.odoms) and self.odoms[i][0] == key) or (not self.odoms and self._done(key)):
                return False
            self.odoms.insert(i, (key, pose))
            del self.odoms[: -self.odom_slots]
            self._pair()
            return True

    def _done(self, key: int) -> bool:
        return key <= self.answered or (self.ready is not None and key <= self.ready[0])

    def _nearest_odom(self, key: int) -> tuple[int, Pose] | None:
        """The odometry nearest to a scan stamped `key`, once none nearer can come; else None."""
        i = bisect.bisect_left(self.odoms, key, key=lambda item: item[0])
        if i == len(self.odoms):
            return None  # every odometry is older: a nearer one may still come
        after = self.odoms[i]
        if after[0] == key or i == 0:
            return after
        before = self.odoms[i - 1]
        return after if after[0] - key < key - before[0] else before

    def _pair(self) -> None:
        """Make the newest scan that can be paired ready, and drop every scan older than it."""
        for key in sorted(self.scans, reverse=True):
            odom = self._nearest_odom(key)
            if odom is None:
                continue
            scan = self.scans[key]
            for old in [k for k in self.scans if k <= key]:
                del self.scans[old]
            if abs(odom[0] - key) > self.tolerance:
                self.far += 1
                if self.on_far is not None:
                    self.on_far(key, odom[0])
                return
            self.ready = (key, scan, odom[1])
            self.cond.notify_all()
            return

    def wait_newest(self, timeout: float) -> tuple[int, Scan, Pose] | None:
        """The newest complete pair not yet handed out, waiting up to `timeout` s; None if none."""
        with self.cond:
            if self.ready is None and not self.closed:
                self.cond.wait(timeout)
            ready, self.ready = self.ready, None
            if ready is not None:
                self.answered = ready[0]
            return ready

    def forget(self) -> None:
        """A new world (its clock went back): answer its observations from scratch."""
        with self.cond:
            self.scans.clear()
            self.odoms.clear()
            self.ready = None
            self.answered = -1
            self.newest_seen = -1

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()


# ---- the node --------------------------------------------------------------------------------


class AgentNode:
    """Zenoh subscriptions and publications of one robot around a controller.

    `controller` needs step(scan, pose) -> StepResult, set_goal(goal), barrier_snapshot() (None:
    no learned barrier, nothing published on nmpc/barrier); learn() is called after each answer
    if it exists, and `controller.settings.nmpc.dt` is read if present (for plan stamps).
    """

    def __init__(self, session, controller, settings: NodeSettings):
        self.session = session
        self.controller = controller
        self.settings = settings
        self.keys = RobotKeys(settings.robot, key_prefix(settings.key_prefix))
        self.frame = odom_frame(settings.robot)
        self.warn = Throttled(settings.warn_period_s)
        self.size_limit = SizeLimit(settings.size_limits)
        self.pairer = ObservationPairer(
            settings.pending_slots, settings.odom_slots, settings.pair_tolerance_s, self._unpaired
        )
        self.stop = threading.Event()
        self.clock = -math.inf  # newest simulation time seen on `clock`, s
        self.goal_lock = threading.Lock()
        self.pending_goal: tuple[float, ...] | None = None
        self.last_barrier_t = -math.inf
        self.last_local_path = None
        self.steps = 0
        self.cycle_cpu_start: float | None = None  # process CPU time at the start of the last control step
        self.dt = float(getattr(getattr(getattr(controller, "settings", None), "nmpc", None), "dt", 0.05))
        self.token = None
        fast = dict(express=True)
        keys = self.keys
        self.cmd_pub = declare_publisher(session, keys.cmd_vel, **fast)
        self.plan_pub = declare_publisher(session, keys.plan)
        self.diag_pub = declare_publisher(session, keys.diagnostics)
        self.barrier_pub = declare_publisher(session, keys.barrier)
        self.subgoal_pub = declare_publisher(session, keys.subgoal)
        self.local_path_pub = declare_publisher(session, keys.local_path)
        self.tracks_pub = declare_publisher(session, keys.tracks)
        self.had_tracks = False
        self.subs = [
            session.declare_subscriber(keys.scan, self._guarded("scan", self.on_scan)),
            session.declare_subscriber(keys.odom, self._guarded("odom", self.on_odom)),
            session.declare_subscriber(keys.goal_pose, self._guarded("goal_pose", self.on_goal)),
            session.declare_subscriber(GlobalKeys(self.keys.key_prefix).clock, self._guarded("clock", self.on_clock)),
        ]
        self.worker = threading.Thread(target=self._work, name=f"{settings.robot}-control", daemon=True)

    # -- Zenoh callbacks: decode, validate, file; never raise, never compute ------------------
    def _guarded(self, what: str, handler: Callable[[bytes], None]):
        def callback(sample) -> None:
            try:
                payload = self.size_limit.payload(sample)  # None: over its size limit, dropped undecoded
                if payload is not None:
                    handler(payload)
            except Exception as exc:  # noqa: BLE001 - bad input must never kill the agent
                self.warn(
                    f"{what}:{type(exc).__name__}",
                    "%s: skipping a bad message: %s",
                    what,
                    str(exc)[:200] or type(exc).__name__,
                )

        return callback

    def on_scan(self, payload: bytes) -> None:
        msg = decode(payload, LASER_SCAN)
        scan = scan_from_msg(msg)
        key = stamp_key(msg.header.stamp)
        if self._stale(key, "scan"):
            return
        self.pairer.add_scan(key, scan)

    def on_odom(self, payload: bytes) -> None:
        msg = decode(payload, ODOMETRY)
        pose = pose_from_odom(msg)
        key = stamp_key(msg.header.stamp)
        if self._stale(key, "odom"):
            return
        self.pairer.add_odom(key, pose)

    def on_goal(self, payload: bytes) -> None:
        goal = goal_from_pose_stamped(decode(payload, POSE_STAMPED))
        with self.goal_lock:
            self.pending_goal = goal
        log.info("new goal (%.3f, %.3f, %.3f)", *goal)

    def on_clock(self, payload: bytes) -> None:
        stamp = decode(payload, CLOCK_TYPE).clock
        _check_stamp(stamp)
        t = seconds_from_stamp(stamp)
        if t < self.clock - self.settings.restart_jump_s:
            log.info("clock went back from %.2f to %.2f s: a new world, starting over", self.clock, t)
            self.pairer.forget()
            self.last_barrier_t = -math.inf
        self.clock = t

    def _unpaired(self, scan_key: int, odom_key: int) -> None:
        self.warn(
            "unpaired",
            "scan stamped %.3f s: the nearest odometry (%.3f s) is %.3f s away, more than "
            "--pair-tolerance %.3f s: skipped",
            scan_key * 1e-9,
            odom_key * 1e-9,
            abs(odom_key - scan_key) * 1e-9,
            self.settings.pair_tolerance_s,
        )

    def _stale(self, key: int, what: str) -> bool:
        t = key * 1e-9
        if t < self.clock - self.settings.stale_after_s:
            self.warn("stale_" + what, "%s stamped %.3f s is stale (clock %.3f s): skipped", what, t, self.clock)
            return True
        return False

    # -- the control loop, on its own thread ---------------------------------------------------
    def start(self) -> None:
        self.worker.start()
        self.token = self.session.liveliness().declare_token(self.keys.agent_token)

    def _work(self) -> None:
        while not self.stop.is_set():
            observation = self.pairer.wait_newest(0.1)
            if observation is None or self.stop.is_set():
                continue
            key, scan, pose = observation
            if key * 1e-9 < self.clock - self.settings.stale_after_s:
                self.warn(
                    "stale",
                    "observation %.3f s went stale (clock %.3f s) before its step: skipped",
                    key * 1e-9,
                    self.clock,
                )
                continue
            self._apply_pending_goal()
            self.control_step(key, scan, pose)

    def _apply_pending_goal(self) -> None:
        with self.goal_lock:
            goal, self.pending_goal = self.pending_goal, None
        if goal is not None:
            try:
                self.controller.set_goal(goal)
            except Exception as exc:  # noqa: BLE001
                self.warn("goal", "goal %s rejected: %s", goal, exc)

    def control_step(self, key: int, scan: Scan, pose: Pose) -> None:
        cpu_ms = self._cycle_cpu_ms()
        try:
            result = self.controller.step(scan, pose)
        except Exception as exc:  # noqa: BLE001 - brake rather than die or stay silent
            self.warn("step", "control step at %.3f s failed, braking: %r", key * 1e-9, exc)
            self.publish_command(key, (0.0, 0.0))
            return
        command = safe_command(result.command)
        if command != tuple(result.command):
            self.warn("nan", "controller returned a non-finite command %s: braking", result.command)
        self.publish_command(key, command)
        self.steps += 1
        try:
            self.plan_pub.put(encode(plan_msg(key, result.plan, self.dt, self.frame), PATH))
            self.diag_pub.put(encode(diagnostics_msg(key, result.diagnostics, self.frame, cpu_ms), DIAGNOSTICS))
            if getattr(result, "subgoal", None) is not None:
                self.subgoal_pub.put(encode(subgoal_msg(key, result.subgoal, self.frame), POINT_STAMPED))
                path = getattr(result, "local_path", None)
                if path is not None and path is not self.last_local_path:  # new only at the planner's rate
                    self.last_local_path = path
                    self.local_path_pub.put(encode(local_path_msg(key, path, self.frame), PATH))
            tracks = getattr(result, "tracks", ())
            if tracks or self.had_tracks:  # once more when they end, so the viewer clears them
                self.tracks_pub.put(encode(tracks_msg(key, tracks, self.frame), MARKER_ARRAY))
            self.had_tracks = bool(tracks)
            if key * 1e-9 - self.last_barrier_t >= self.settings.barrier_period_s:
                self.last_barrier_t = key * 1e-9
                snapshot = self.controller.barrier_snapshot()
                if snapshot is not None:
                    self.barrier_pub.put(encode(barrier_msg(snapshot, self.frame), BARRIER))
        except Exception as exc:  # noqa: BLE001 - the command is out; telemetry must not kill the loop
            self.warn("telemetry", "could not publish plan/diagnostics/barrier: %r", exc)
        self.learn()

    def _cycle_cpu_ms(self) -> float:
        """Process CPU time (all threads) since the previous control step started, ms; 0 at first.
        It covers that step, its learning and telemetry, and the Zenoh threads' work meanwhile."""
        now = time.process_time()
        last, self.cycle_cpu_start = self.cycle_cpu_start, now
        return 0.0 if last is None else 1000.0 * (now - last)

    def learn(self) -> None:
        """Train on the scan just answered, now that its command is out (off the latency path)."""
        learn = getattr(self.controller, "learn", None)
        if learn is None:
            return
        try:
            learn()
        except Exception as exc:  # noqa: BLE001
            self.warn("learn", "barrier update failed: %r", exc)

    def publish_command(self, key: int, command: tuple[float, float]) -> None:
        msg = cmd_vel_msg(self.settings.robot, key, command)
        if self.settings.cmd_vel_type == "twist":
            self.cmd_pub.put(encode(msg.twist, TWIST))
        else:
            self.cmd_pub.put(encode(msg, TWIST_STAMPED))

    # -- shutdown ------------------------------------------------------------------------------
    def shutdown(self, join_timeout: float = 1.0) -> None:
        """Stop the worker, send (0, 0) answering the newest observation seen, drop the token."""
        self.stop.set()
        self.pairer.close()
        self.worker.join(join_timeout)
        for sub in self.subs:
            sub.undeclare()
        key = max(self.pairer.newest_seen, 0)
        try:
            self.publish_command(key, (0.0, 0.0))
        except Exception as exc:  # noqa: BLE001
            log.warning("could not send the final zero command: %r", exc)
        if self.token is not None:
            self.token.undeclare()
            self.token = None


# ---- command line ----------------------------------------------------------------------------


def parse_goal(values: list[str]) -> tuple[float, ...]:
    try:
        goal = tuple(float(v) for v in values)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--goal takes numbers X Y [THETA], got {' '.join(values)}") from None
    if len(goal) not in (2, 3) or not _finite(*goal):
        raise argparse.ArgumentTypeError(f"--goal takes 2 or 3 finite numbers X Y [THETA], got {' '.join(values)}")
    return goal


#: `nmpc-lbf agent --help`'s description (the module docstring has the decisions).
HELP_DESCRIPTION = """\
One robot's decentralized controller (--method) over Zenoh. Subscribes
ROBOT/scan, ROBOT/odom, ROBOT/goal_pose and clock; publishes ROBOT/cmd_vel and
ROBOT/nmpc/* (plan, diagnostics, barrier, subgoal, local_path); prints "agent
ready" once its solver is built. Writes no files.
Exit codes: 0 stopped by SIGINT/SIGTERM (after braking), 2 bad arguments."""


def build_parser() -> argparse.ArgumentParser:
    from robot_agent.methods import DEFAULT_METHOD, METHODS
    from robot_agent.settings import add_settings_arguments

    parser = argparse.ArgumentParser(
        prog="nmpc-lbf agent",
        usage="%(prog)s --robot ROBOT [--goal X Y [THETA]] [--OPTION ...]",
        description=HELP_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--robot", required=True, help="robot name: the agent uses only the keys under ROBOT/")
    parser.add_argument(
        "--goal",
        nargs="+",
        metavar="X Y [THETA]",
        help="goal of the axle centre in the odometry frame, m and rad (also settable on ROBOT/goal_pose)",
    )
    parser.add_argument(
        "--connect", default=None, help=f"router endpoint (default: the --config file's, else {DEFAULT_ENDPOINT})"
    )
    add_config_argument(parser)
    parser.add_argument(
        "--method",
        choices=METHODS,
        default=DEFAULT_METHOD,
        help="the controller (robot_agent.methods); the settings below go on top of its own (default: %(default)s)",
    )
    d = NodeSettings(robot="x")
    parser.add_argument(
        "--stale-after",
        type=positive,
        default=d.stale_after_s,
        help="skip observations older than this behind `clock`, s (default: %(default)s)",
    )
    parser.add_argument(
        "--cmd-vel-type",
        choices=sorted(CMD_VEL_TYPES),
        default=d.cmd_vel_type,
        help="message on ROBOT/cmd_vel: TwistStamped, or Twist (a TurtleBot3 on ROS 2 Humble) (default: %(default)s)",
    )
    parser.add_argument(
        "--pair-tolerance",
        type=float,
        default=d.pair_tolerance_s,
        metavar="S",
        help="skip a scan whose nearest odometry is more than S s away in stamp (default: %(default)s)",
    )
    add_key_prefix_argument(parser)
    add_size_limit_argument(parser)
    add_settings_arguments(parser)
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        goal = parse_goal(args.goal) if args.goal else None
        RobotKeys(args.robot)
        size_limits = tuple(parse_size_limits(args.size_limit).items())
    except (argparse.ArgumentTypeError, SizeLimitError, ValueError) as exc:
        parser.error(str(exc))
    if not args.pair_tolerance >= 0:
        parser.error("--pair-tolerance must be >= 0")
    from robot_agent.methods import build_controller, method_settings
    from robot_agent.settings import SettingsError, overrides_from_args

    overrides = overrides_from_args(args)
    try:
        method_settings(args.method, overrides)
    except SettingsError as exc:
        parser.error(str(exc))
    settings = NodeSettings(
        robot=args.robot,
        goal=goal,
        connect=endpoint_of(args.connect, args.config),
        config=args.config,
        stale_after_s=args.stale_after,
        cmd_vel_type=args.cmd_vel_type,
        pair_tolerance_s=args.pair_tolerance,
        key_prefix=args.key_prefix,
        size_limits=size_limits,
    )

    stop = stop_event_on_signals()

    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already fixed by an earlier parallel call: harmless
        pass
    t0 = time.perf_counter()
    controller = build_controller(args.method, overrides, goal=goal)
    freeze_heap()
    log.info("%s: %s controller built in %.2f s (goal %s)", args.robot, args.method, time.perf_counter() - t0, goal)
    if stop.is_set():
        controller.close()
        return 0
    try:
        with open_session(settings.connect, file=settings.config) as session:
            node = AgentNode(session, controller, settings)
            node.start()
            print("agent ready", flush=True)
            log.info("%s: session %s connected to %s", args.robot, session.zid(), settings.connect)
            try:
                while not stop.wait(5.0):
                    pass
            finally:
                node.shutdown()
                log.info("%s: stopped after %d control steps", args.robot, node.steps)
    finally:
        controller.close()
    exit_now(0)
    return 0


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: destroying the CasADi solver takes about 1 s,
    which would blow the launcher's 2 s Ctrl-C budget, and nothing is left to clean up here."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
