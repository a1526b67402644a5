"""AgentNode: one robot's control loop over Zenoh (its command line, `nmpc-lbf agent`, is robot_agent.agent_cli).

A thin shell around a controller of robot_agent.methods (`--method`, default nmpc_lbf). It sees
only its own robot (every key under `--key-prefix NS/` if given):

    subscribes  <robot>/scan, <robot>/odom, <robot>/goal_pose, clock
    publishes   <robot>/cmd_vel (TwistStamped stamped with the control tick it answers, or a plain Twist
                with --cmd-vel-type twist), <robot>/nmpc/plan, diagnostics, subgoal, local_path,
                tracks, and barrier (~1 Hz, only for a learned barrier)
    declares    the liveliness token <robot>/agent once the solver is built ("agent ready")

Callbacks only decode, validate (robot_agent.ros_messages) and file; one worker thread runs the
control step at every tick (robot_agent.control_ticks.ControlTicks): each `clock` tick at least 0.75 Ts
after the last, or without a clock (a real robot) every Ts of wall time, stamped with the newest
odometry. A step takes the newest odometry as the pose and the newest scan with the odometry at its
stamp (robot_agent.pairing), then runs `controller.learn()`; so a 5 Hz LiDAR still gets 20 Hz
control. Each tick is answered at most once; oversized, garbage and stale inputs are skipped with
rate-limited warnings; a failed step brakes; SIGINT/SIGTERM brakes, then exits 0.
docs/architecture.md ("The agent, one control step") has the details.
"""

from __future__ import annotations

from nmpc_lbf.process_tuning import single_threaded

single_threaded()  # before numpy or torch load their thread pools (N agents share the cores)

import logging  # noqa: E402
import math  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Callable  # noqa: E402

from nmpc_lbf.wire.codec import decode, encode, seconds_from_key, seconds_from_stamp, stamp_key, warm_up  # noqa: E402
from nmpc_lbf.wire.forms import WireForm  # noqa: E402
from nmpc_lbf.wire.keys import RobotKeys, key_prefix  # noqa: E402
from nmpc_lbf.wire.limits import SizeLimit  # noqa: E402
from nmpc_lbf.wire.session import DEFAULT_ENDPOINT  # noqa: E402
from robot_agent.agent_wire import AgentEndpoints, Inputs  # noqa: E402
from robot_agent.control_ticks import ControlTicks  # noqa: E402
from robot_agent.observation import Pose, Scan  # noqa: E402
from robot_agent.pairing import ObservationPairer  # noqa: E402
from robot_agent.ros_messages import (  # noqa: E402
    BARRIER,
    CLOCK_TYPE,
    DIAGNOSTICS,
    LASER_SCAN,
    MARKER_ARRAY,
    ODOMETRY,
    PATH,
    POINT_STAMPED,
    POSE_STAMPED,
    TWIST,
    TWIST_STAMPED,
    barrier_msg,
    check_stamp,
    cmd_vel_msg,
    diagnostics_msg,
    goal_from_pose_stamped,
    local_path_msg,
    odom_frame,
    plan_msg,
    pose_from_odom,
    safe_command,
    scan_from_msg,
    subgoal_msg,
    tracks_msg,
)
from robot_agent.throttled_warnings import Throttled  # noqa: E402

log = logging.getLogger("agent")

#: Every type the agent decodes or encodes: warmed up before it declares itself ready (codec.warm_up).
WIRE_TYPES = (LASER_SCAN, ODOMETRY, POSE_STAMPED, CLOCK_TYPE, TWIST_STAMPED, TWIST)
WIRE_TYPES += (PATH, DIAGNOSTICS, BARRIER, POINT_STAMPED, MARKER_ARRAY)  # what it sends besides cmd_vel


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
    input_wait_s: float = 0.5
    """Wall time a tick waits for the odometry or scan its stream's period says is due by then."""
    pair_tolerance_s: float = 0.1
    """A scan whose nearest odometry is farther than this in stamp is skipped (with a warning)."""
    key_prefix: str = ""
    """Every key under `key_prefix/` (a zenoh-bridge-ros2dds namespace); "" for none."""
    cmd_vel_type: str = "twist_stamped"
    """What `<robot>/cmd_vel` carries: "twist_stamped" or "twist" (a key of CMD_VEL_TYPES)."""
    size_limits: tuple[tuple[str, int], ...] = ()
    """Overrides of nmpc_lbf.wire.limits.DEFAULT_LIMITS: larger payloads are dropped undecoded."""
    wire: str = "bridge"
    """The wire form (nmpc_lbf.wire.forms): zenoh-bridge-ros2dds keys, or rmw_zenoh's."""
    domain_id: int = 0
    """The ROS domain of the rmw_zenoh form."""


class AgentNode:
    """Zenoh subscriptions and publications of one robot around a controller.

    `controller` is a robot_agent.controller_protocol.ControllerProtocol; the node calls
    step(scan, pose, scan_pose=..., t=...), set_goal(goal), barrier_snapshot() (None: nothing
    published on nmpc/barrier) and learn() after each answer, and reads settings.nmpc.dt for plan
    stamps. A stand-in without learn() or settings also runs (no learning; dt 0.05 s).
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
        self.ticks = ControlTicks(0.75 * self.dt)
        self.waiting_since: tuple[int, float] | None = None  # (tick, wall time) waiting for its inputs
        self.endpoints = AgentEndpoints(
            session,
            self.keys,
            WireForm(settings.wire, settings.domain_id, self.keys.key_prefix),
            settings.cmd_vel_type,
            Inputs(
                scan=self._guarded("scan", self.on_scan),
                odom=self._guarded("odom", self.on_odom),
                goal_pose=self._guarded("goal_pose", self.on_goal),
                clock=self._guarded("clock", self.on_clock),
            ),
        )
        self.had_tracks = False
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
        check_stamp(stamp)
        t = seconds_from_stamp(stamp)
        if t < self.clock - self.settings.restart_jump_s:
            log.info("clock went back from %.2f to %.2f s: a new world, starting over", self.clock, t)
            self.pairer.forget()
            self.ticks.forget()
            self.last_barrier_t = -math.inf
        self.clock = t
        self.ticks.add(stamp_key(stamp))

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
        warm_up(WIRE_TYPES)  # a type's first encode costs up to 47 ms: not inside a control tick
        self.worker.start()
        self.endpoints.declare_ready()

    def _work(self) -> None:
        next_timer = time.monotonic()
        while not self.stop.is_set():
            timeout = 0.1
            if self.clock == -math.inf:  # no clock (a real robot): tick every Ts of wall time
                next_timer, timeout = self._timer_tick(next_timer)
            tick = self.ticks.wait(timeout)
            if tick is None or self.stop.is_set():
                continue
            if self.clock != -math.inf and not self._inputs_in(tick):
                continue  # a simulated clock's tick: its odometry or scan is still on its way
            inputs = self.pairer.newest()  # after the wait: what came meanwhile counts
            if inputs is None:  # no scan paired yet: the tick stays due
                self.pairer.wait_pair(0.05)
                continue
            if tick * 1e-9 < self.clock - self.settings.stale_after_s:
                self.ticks.answer(tick)
                self.warn(
                    "stale", "tick %.3f s went stale (clock %.3f s) before its step: skipped", tick * 1e-9, self.clock
                )
                continue
            self._apply_pending_goal()
            scan, scan_pose, _, pose = inputs
            self.control_step(tick, scan, pose, scan_pose)
            self.ticks.answer(tick)

    def _inputs_in(self, tick: int) -> bool:
        """Are the inputs stamped up to this tick in? Zenoh does not keep the order of messages on
        different keys, so a tick can arrive before its odometry or scan: wait for those the streams'
        own periods say are due (robot_agent.pairing.ObservationPairer.expects), up to
        input_wait_s of wall time after the tick was first seen. That keeps lockstep runs exact.
        Only for `clock` ticks: without a clock (a real robot) a tick goes with what is in."""
        if self.pairer.expects(tick) is None:
            self.waiting_since = None
            return True
        now = time.monotonic()
        if self.waiting_since is None or self.waiting_since[0] != tick:
            self.waiting_since = (tick, now)
        if now - self.waiting_since[1] >= self.settings.input_wait_s:
            self.warn(
                "late_input",
                "tick %.3f s: %s not in after %.2f s: going on without it",
                tick * 1e-9,
                self.pairer.expects(tick),
                self.settings.input_wait_s,
            )
            self.waiting_since = None
            return True
        self.pairer.wait_input(0.005)
        return False

    def _timer_tick(self, next_timer: float) -> tuple[float, float]:
        """Without a clock: at every Ts of wall time, a tick stamped with the newest odometry (if
        it is new). Returns the next tick's time and how long to wait for it."""
        now = time.monotonic()
        if now >= next_timer:
            newest = self.pairer.newest()
            if newest is not None:
                self.ticks.add(newest[2], min_gap_s=0.0)
            next_timer = max(next_timer + self.dt, now)
        return next_timer, max(0.0, min(0.1, next_timer - now))

    def _apply_pending_goal(self) -> None:
        with self.goal_lock:
            goal, self.pending_goal = self.pending_goal, None
        if goal is not None:
            try:
                self.controller.set_goal(goal)
            except Exception as exc:  # noqa: BLE001
                self.warn("goal", "goal %s rejected: %s", goal, exc)

    def control_step(self, key: int, scan: Scan, pose: Pose, scan_pose: Pose | None = None) -> None:
        """The step of the tick stamped `key`: the newest scan (taken at `scan_pose`) and odometry `pose`."""
        cpu_ms = self._cycle_cpu_ms()
        try:
            result = self.controller.step(scan, pose, scan_pose=scan_pose, t=seconds_from_key(key))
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
            self.endpoints.plan.put(encode(plan_msg(key, result.plan, self.dt, self.frame), PATH))
            self.endpoints.diagnostics.put(
                encode(diagnostics_msg(key, result.diagnostics, self.frame, cpu_ms), DIAGNOSTICS)
            )
            if getattr(result, "subgoal", None) is not None:
                self.endpoints.subgoal.put(encode(subgoal_msg(key, result.subgoal, self.frame), POINT_STAMPED))
                path = getattr(result, "local_path", None)
                if path is not None and path is not self.last_local_path:  # new only at the planner's rate
                    self.last_local_path = path
                    self.endpoints.local_path.put(encode(local_path_msg(key, path, self.frame), PATH))
            tracks = getattr(result, "tracks", ())
            if tracks or self.had_tracks:  # once more when they end, so the viewer clears them
                self.endpoints.tracks.put(encode(tracks_msg(key, tracks, self.frame), MARKER_ARRAY))
            self.had_tracks = bool(tracks)
            if key * 1e-9 - self.last_barrier_t >= self.settings.barrier_period_s:
                self.last_barrier_t = key * 1e-9
                snapshot = self.controller.barrier_snapshot()
                if snapshot is not None:
                    self.endpoints.barrier.put(encode(barrier_msg(snapshot, self.frame), BARRIER))
        except Exception as exc:  # noqa: BLE001 - the command is out; telemetry must not kill the loop
            self.warn("telemetry", "could not publish plan/diagnostics/barrier: %r", exc)
        self.learn()

    def _cycle_cpu_ms(self) -> float:
        """Process CPU time (all threads) since the previous control step started, ms; 0 at first.
        It covers that step, its learning and telemetry, and the Zenoh threads' work meanwhile, and
        the learner process's update collected in it (robot_agent.learner_process)."""
        now = time.process_time()
        last, self.cycle_cpu_start = self.cycle_cpu_start, now
        source = getattr(self.controller, "barrier_source", None)
        learner_ms = source.take_process_cpu_ms() if source is not None else 0.0
        return 0.0 if last is None else 1000.0 * (now - last) + learner_ms

    def learn(self) -> None:
        """Train on a new scan, now that its command is out (off the latency path)."""
        learn = getattr(self.controller, "learn", None)
        if learn is None:
            return
        try:
            learn()
        except Exception as exc:  # noqa: BLE001
            self.warn("learn", "barrier update failed: %r", exc)

    def publish_command(self, key: int, command: tuple[float, float]) -> None:
        self.endpoints.publish_command(cmd_vel_msg(self.settings.robot, key, command), encode)

    # -- shutdown ------------------------------------------------------------------------------
    def shutdown(self, join_timeout: float = 1.0) -> None:
        """Stop the worker, send (0, 0) answering the newest observation seen, drop the token."""
        self.stop.set()
        self.pairer.close()
        self.ticks.close()
        self.worker.join(join_timeout)
        self.endpoints.close_inputs()
        key = max(self.pairer.newest_seen, 0)
        try:
            self.publish_command(key, (0.0, 0.0))
        except Exception as exc:  # noqa: BLE001
            log.warning("could not send the final zero command: %r", exc)
        self.endpoints.close()
