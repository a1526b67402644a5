"""The safety monitor: every command checked against the raw scan before it leaves (docs/safety_monitor.md).

Independent of the NMPC and of the learned barrier, as Nav2's collision_monitor is of its planner:
the robot's footprint (a circle of the robot's radius plus a margin around the axle) is swept
along the command's arc for as far as the base goes before it stands still: the previous command
runs on for the odometry's age and the latency, then this one for one control period, then the
base brakes at its acceleration limit (from the faster of the two: a base slowing down to the new
command cannot brake faster than that limit either). If a return of the scan is in the way, the
command is scaled (v and w together, so the arc stays the same) to the largest fraction whose
stopping path is clear; below a crawl its v is stopped and its w kept (turning in place moves no
part of a circular footprint). It never adds motion of its own.

Time is counted (docs/safety_monitor.md): the returns are placed around the robot as it is now (the
odometry pose against the pose at the scan's stamp: a 5 Hz scan is up to 0.2 s old), and they
close on it while it stops, from the scan's stamp on: a return of a tracked moving obstacle at the
track's velocity, any other at `monitor_closing_speed` (the top speed of a robot of the fleet: the
other robot in a corridor is untracked without the tracker). A return of an object-sized cluster
(object_returns: a robot, a disc, a pillar) may close from any direction, straight at where the
footprint is by then; a wall's return only head-on against the path (a wall does not move, and a
robot beside one is a cluster of its own).

"In the way" for a return at distance d from the axle: the swept footprint comes closer to it
than min(radius + margin, d), d taken where the return has moved to by then. A return already
inside the margin therefore only blocks motion that brings the body closer still: the robot may
always turn in place (its footprint is a circle) or move away.

Readings follow REP-117 as robot_agent.sampling does (robot_agent.scan_barrier.scan_returns).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from nmpc_lbf.turtlebot3 import ROBOT_RADIUS
from robot_agent.observation import Pose, Scan
from robot_agent.scan_barrier import scan_returns
from robot_agent.settings_error import SettingsError
from robot_agent.tracker import Track, TrackerSettings, cluster_runs

#: Path samples along the swept arc are at most this far apart, m (the distance between two of
#: them dips below its value at the samples by under 0.1 mm).
_PATH_STEP = 0.005
#: A scaled command slower than this is stopped instead, m/s.
_CRAWL = 0.005
#: A return within a track's radius plus this of its predicted centre moves with the track, m.
_TRACK_SLACK = 0.05
#: Longest age of a scan or odometry the monitor counts, s: the agent skips older observations
#: (robot_agent.node's stale_after_s), so a longer one is a missing stamp, not half a second of motion.
_MAX_AGE_S = 0.5
_ANSWER_MEMORY_S = 1.0
"""How far back the gaps between the agent's answers count toward the hold (SafetyMonitor.hold)."""
#: Bisection steps for the largest clear scale when returns move (1/4096 of the command).
_SCALE_STEPS = 12

ACTION_NONE, ACTION_SLOW, ACTION_STOP = "", "slow", "stop"


@dataclass(frozen=True)
class SafetyMonitorSettings:
    """The safety monitor on the raw scan (robot_agent.safety_monitor): the last check of every command."""

    safety_monitor: bool = True
    """Check every command against the raw scan.
    The monitor slows or stops it (off in the paper and no_barrier methods)."""
    monitor_margin: float = 0.02
    """Clearance of the swept footprint from returns, m.
    Beyond the robot's radius (0.105 m)."""
    monitor_decel: float = 1.0
    """Braking the monitor counts on, m/s^2.
    The TurtleBot3 base's linear acceleration limit."""
    monitor_closing_speed: float = 0.22
    """Speed an untracked return may close at, m/s.
    Head-on against the path: the top speed of a robot of the fleet (0: returns are still)."""

    def __post_init__(self) -> None:
        if not (self.monitor_margin >= 0 and self.monitor_decel > 0):
            raise SettingsError("monitor_margin must be >= 0, monitor_decel > 0")
        if not self.monitor_closing_speed >= 0:
            raise SettingsError(f"monitor_closing_speed must be >= 0, got {self.monitor_closing_speed}")


@dataclass(frozen=True)
class MonitorVerdict:
    """What the monitor did to one command."""

    command: tuple[float, float]  # (v, w) to publish
    action: str  # ACTION_NONE (untouched), ACTION_SLOW or ACTION_STOP
    scale: float  # the factor applied to v and w, 1 when untouched; 0 when stopped (v only: w is kept)
    clearance_m: float  # the body's distance to the scan's nearest return, m (range_max - radius if none)


@dataclass(frozen=True)
class SeenScan:
    """A scan's returns in the odometry frame, seen from `scan_pose`, and which are an object's.
    The same on every step that checks this scan (a 5 Hz scan is checked on four 20 Hz steps),
    so the monitor keeps the last one (SafetyMonitor._seen)."""

    scan: Scan
    scan_pose: Pose
    world: np.ndarray
    objects: TrackerSettings | None  # what makes a cluster of returns an object (None: all are walls)

    def shows(self, scan: Scan, scan_pose: Pose) -> bool:
        """Whether this is `scan` (the same object: a scan is not changed once taken) seen from an equal pose."""
        return scan is self.scan and scan_pose == self.scan_pose

    @cached_property
    def anywhere(self) -> np.ndarray | None:
        """(n,) whether each return is an object's (object_returns), None when all are walls.
        Judged on first use: only a sweep with a return within its reach asks, and on most steps
        none is (the clusters cost more than the rest of the check)."""
        return object_returns(self.world, self.objects) if self.objects is not None else None


@dataclass(frozen=True)
class Returns:
    """A scan's returns around the robot as it is now, and how they move.

    points: (n, 2) in the axle's frame at the odometry pose; velocity: (n, 2) m/s in that frame
    (a track's, 0 for the rest); closing: (n,) m/s of an untracked return, head-on against the
    path, or where `anywhere` is set (an object's return) straight at the footprint; age_s: how
    long they have moved when the sweep starts (odometry stamp - scan stamp); seen: the scan
    they come from, for `anywhere` (None: all are walls)."""

    points: np.ndarray
    velocity: np.ndarray
    closing: np.ndarray
    age_s: float
    seen: SeenScan | None = None

    @property
    def anywhere(self) -> np.ndarray | None:
        """(n,) whether each return is an object's (SeenScan.anywhere), None when all are walls."""
        return self.seen.anywhere if self.seen is not None else None

    @property
    def still(self) -> bool:
        return not (np.any(self.velocity) or np.any(self.closing))

    def reach(self, seconds: float) -> np.ndarray:
        """How far each return may move within `seconds` of the sweep's start, m."""
        return (np.hypot(self.velocity[:, 0], self.velocity[:, 1]) + self.closing) * (self.age_s + seconds)


@dataclass(frozen=True)
class Sweep:
    """The speed profile of one candidate command: `committed` m at the previous speed over
    `committed_s` s, then `speed` m/s for `hold` s, then braking from `top` m/s at `decel`."""

    committed: float
    committed_s: float
    speed: float
    hold: float
    top: float
    decel: float

    @property
    def length(self) -> float:
        return self.committed + self.speed * self.hold + self.top * self.top / (2.0 * self.decel)

    @property
    def duration(self) -> float:
        return self.committed_s + self.hold + self.top / self.decel

    def times(self, lengths: np.ndarray) -> np.ndarray:
        """Seconds after the sweep's start at which the axle has covered each of `lengths` m."""
        held = self.committed + self.speed * self.hold
        first = self.committed_s * lengths / self.committed if self.committed > 0 else np.full_like(lengths, 0.0)
        second = self.committed_s + (lengths - self.committed) / self.speed if self.speed > 0 else lengths * 0.0
        gone = np.maximum(0.0, lengths - held)
        root = np.sqrt(np.maximum(0.0, self.top * self.top - 2.0 * self.decel * gone))
        third = self.committed_s + self.hold + (self.top - root) / self.decel
        return np.where(lengths <= self.committed, first, np.where(lengths <= held, second, third))


def arc_points(v: float, w: float, lengths: np.ndarray) -> np.ndarray:
    """(len(lengths), 2) axle positions in the robot's frame after travelling `lengths` m along the
    unicycle arc of (v, w) from the origin, heading +x (backwards for v < 0)."""
    kappa = w / abs(v)
    half = 0.5 * kappa * lengths
    sign = math.copysign(1.0, v)
    x = sign * lengths * np.sinc(kappa * lengths / np.pi)  # sin(k s) / k
    y = sign * lengths * np.sin(half) * np.sinc(half / np.pi)  # (1 - cos(k s)) / k
    return np.stack([x, y], axis=1)


def arc_tangents(v: float, w: float, lengths: np.ndarray) -> np.ndarray:
    """(len(lengths), 2) unit directions of motion along the arc of arc_points."""
    heading = w / abs(v) * lengths
    return math.copysign(1.0, v) * np.stack([np.cos(heading), np.sin(heading)], axis=1)


def free_length(points: np.ndarray, v: float, w: float, length: float, keep: float) -> float:
    """How far along the arc of (v, w) the axle may go, up to `length` m, before the footprint
    (radius `keep`) comes closer to any of `points` (robot frame, still) than min(keep, its distance now)."""
    still = Returns(points, np.zeros_like(points), np.zeros(len(points)), 0.0)
    return free_length_moving(still, v, w, Sweep(0.0, 0.0, 1.0, length, 0.0, 1.0), keep)


def free_length_moving(returns: Returns, v: float, w: float, sweep: Sweep, keep: float) -> float:
    """How far along the arc of (v, w) the axle may go, up to the sweep's length, before the
    footprint (radius `keep`) comes closer to a return than min(keep, the return's distance from
    the axle standing where it is now), each return moved on to when the axle gets there."""
    length = sweep.length
    points = returns.points
    now = np.hypot(points[:, 0], points[:, 1])
    near = now < length + keep + returns.reach(sweep.duration)  # farther returns cannot be reached
    if not np.any(near):
        return length
    steps = max(1, math.ceil(length / _PATH_STEP))
    lengths = np.linspace(0.0, length, steps + 1)[1:]
    path = arc_points(v, w, lengths)
    moved = returns.age_s + sweep.times(lengths)  # (k,) seconds each return has moved by then
    if returns.still and np.all(np.isfinite(moved)):
        return _free_length_still(points[near], path, lengths, length, keep)
    closing = returns.closing[near]
    anywhere = returns.anywhere[near] if returns.anywhere is not None else np.zeros(len(closing), bool)
    where = points[None, near, :] + moved[:, None, None] * returns.velocity[None, near, :]
    head_on = np.where(anywhere, 0.0, closing)[None, :, None] * arc_tangents(v, w, lengths)[:, None, :]
    where = where - moved[:, None, None] * head_on
    # an object's return closes straight at the footprint: every distance to it shrinks by its reach
    shrink = moved[:, None] * np.where(anywhere, closing, 0.0)[None, :]
    threshold = np.minimum(keep, np.linalg.norm(where, axis=2) - shrink) - 1e-9
    blocked = np.any(np.linalg.norm(path[:, None, :] - where, axis=2) - shrink < threshold, axis=1)
    return _free_until(blocked, lengths, length)


def _free_length_still(points: np.ndarray, path: np.ndarray, lengths: np.ndarray, length: float, keep: float) -> float:
    """free_length_moving when nothing moves: each return stays where it is at every path sample,
    so its threshold is computed once, not per sample (the same numbers: moving by 0 m leaves a
    point as it was). A hold escape judges 19 commands on a still scan: 50 ms a call before."""
    threshold = np.minimum(keep, np.linalg.norm(points, axis=1)) - 1e-9
    blocked = np.any(np.linalg.norm(path[:, None, :] - points[None, :, :], axis=2) < threshold, axis=1)
    return _free_until(blocked, lengths, length)


def _free_until(blocked: np.ndarray, lengths: np.ndarray, length: float) -> float:
    """The path length before the first blocked sample (the last free one's), `length` if none is."""
    if not np.any(blocked):
        return length
    first = int(np.argmax(blocked))
    return float(lengths[first - 1]) if first > 0 else 0.0


def returns_seen_from(scan: Scan, scan_pose: Pose, pose: Pose) -> np.ndarray:
    """(n, 2) returns of a scan taken from `scan_pose` (the LiDAR's), in the frame of the axle at
    `pose`: the robot has moved since the scan (a 5 Hz LiDAR's scan is up to 0.2 s old)."""
    world, _ = scan_returns(scan, scan_pose)
    return to_frame(world, pose)


def to_frame(world: np.ndarray, pose: Pose) -> np.ndarray:
    """(n, 2) odometry-frame points in the frame of the axle at `pose`."""
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    dx, dy = world[:, 0] - pose.x, world[:, 1] - pose.y
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy])


def object_returns(world: np.ndarray, settings: TrackerSettings) -> np.ndarray:
    """(n,) whether each return (odometry frame, in ray order) belongs to an object rather than a
    wall: its cluster (split where consecutive returns are over track_cluster_gap apart, as the
    tracker's) reaches at most track_max_radius from its centroid.

    All clusters at once (a loop over them cost a quarter of a millisecond a step): the returns
    laid out cluster by cluster, each centroid summed by bincount, which adds in order from the
    first return as a cluster's mean(axis=0) does, so every centroid has the same bits."""
    objects = np.ones(len(world), dtype=bool)
    order, sizes = cluster_runs(world, settings.track_cluster_gap)
    if not len(order):
        return objects
    label = np.repeat(np.arange(len(sizes)), sizes)
    points = world[order]
    sums = np.stack([np.bincount(label, points[:, 0]), np.bincount(label, points[:, 1])], axis=1)
    offset = points - (sums / sizes[:, None])[label]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    reach = np.maximum.reduceat(np.hypot(offset[:, 0], offset[:, 1]), starts)
    objects[order] = (reach <= settings.track_max_radius)[label]
    return objects


def track_velocities(world: np.ndarray, tracks: Sequence[Track], stamp: float) -> np.ndarray:
    """(n, 2) odometry-frame velocity of each return: the track's it lies on at `stamp` (within
    the track's radius plus _TRACK_SLACK of its predicted centre), NaN where none."""
    velocity = np.full_like(world, np.nan)
    for track in tracks:
        centre = track.predicted(stamp - track.t)
        on = np.hypot(world[:, 0] - centre[0], world[:, 1] - centre[1]) <= track.radius + _TRACK_SLACK
        velocity[on & np.isnan(velocity[:, 0])] = track.velocity
    return velocity


class SafetyMonitor:
    """Slows or stops commands whose stopping path would bring the body within the margin of a return."""

    def __init__(
        self,
        settings: SafetyMonitorSettings,
        dt: float,
        radius: float = ROBOT_RADIUS,
        command_latency: float = 0.0,
        objects: TrackerSettings | None = TrackerSettings(),
    ):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.settings = settings
        self.dt = dt
        self.keep = radius + settings.monitor_margin
        self.radius = radius
        #: what makes a cluster of returns an object, not a wall (object_returns); None: all walls
        self.objects = objects
        #: the base acts on a command this long after it leaves: the agent's command_latency, and at
        #: least one control period (a base taken to act at once, as the ideal world's, is not trusted)
        self.latency = max(command_latency, dt)
        self.interventions = 0
        self.previous_v = 0.0  # the last v let out: it runs on for the latency
        self._sent: list[tuple[float, float]] = []  # (t, v) let out, for the base's speed while it brakes
        self._answers: list[float] = []  # stamps of the steps checked within _ANSWER_MEMORY_S
        #: how long this command is taken to stay in force before the next one (see _hold_for)
        self.hold = dt
        self.last_ms = 0.0  # wall time of the last check, ms (for the benchmark)
        self._seen: SeenScan | None = None  # the last scan checked, in the odometry frame (_seen_scan)

    def committed_length(self, v: float, odometry_age: float = 0.0) -> float:
        """Path length along v's direction that the base still covers before this command acts:
        the odometry's age plus the latency at its speed now (base_speed)."""
        return self.base_speed(v) * (odometry_age + self.latency)

    def base_speed(self, v: float, t: float | None = None) -> float:
        """The base's speed along v's direction, at most: the last command let out, or an earlier,
        faster one less what braking at monitor_decel has taken off since it acted."""
        sign = math.copysign(1.0, v)
        speed = max(0.0, self.previous_v * sign)
        if t is None:
            return speed
        for sent, previous in self._sent:
            braking = self.settings.monitor_decel * max(0.0, t - sent - self.dt)
            speed = max(speed, previous * sign - braking)
        return speed

    def stopping_length(self, speed: float, committed: float = 0.0, previous: float = 0.0) -> float:
        """Path length the axle covers before it stands still: `committed`, then `speed` m/s held
        for one control period, then braking; from `previous` m/s (the base's speed now along this
        direction) it cannot brake faster than the limit, whatever the new command says."""
        top = max(speed, previous)
        return committed + speed * self.hold + top * top / (2.0 * self.settings.monitor_decel)

    def allowed_speed(self, length: float, committed: float = 0.0, previous: float = 0.0) -> float:
        """The largest speed whose stopping length is `length` m (0 if `committed` and braking from
        `previous` alone exceed it)."""
        a, hold = self.settings.monitor_decel, self.hold
        room = max(0.0, length - committed)
        fast = a * (math.sqrt(hold * hold + 2.0 * room / a) - hold)
        if fast >= previous:
            return fast
        return max(0.0, min(previous, (room - previous * previous / (2.0 * a)) / hold))

    def check(
        self,
        scan: Scan,
        command: tuple[float, float],
        scan_pose: Pose | None = None,
        pose: Pose | None = None,
        t: float | None = None,
        tracks: Sequence[Track] = (),
    ) -> MonitorVerdict:
        """The command to publish for this scan, and what was done to it.

        `scan_pose` is the LiDAR's pose when the scan was taken and `pose` the axle's newest
        odometry (both in the odometry frame); without them the scan is taken at the axle, now.
        `t` is the time of this step (default: the odometry's stamp, else the scan's): the
        odometry's age is driven at the base's speed. `tracks` are the moving obstacles seen
        (robot_agent.tracker): their returns move at their velocity, every other return may close
        head-on at monitor_closing_speed."""
        t0 = time.perf_counter()
        self.hold = self._hold_for(t)
        verdict = self._verdict(scan, float(command[0]), float(command[1]), scan_pose, pose, t, tracks)
        self.previous_v = verdict.command[0]
        if t is not None:
            self._sent = [(s, v) for s, v in self._sent if t - s <= self._memory_s()] + [(t, self.previous_v)]
        self.last_ms = 1000.0 * (time.perf_counter() - t0)
        return verdict

    def _hold_for(self, t: float | None) -> float:
        """One control period, or the longest gap between this step and the agent's recent answers
        if longer: an agent that falls behind (realtime, an overloaded computer) answers every few
        ticks, and the base runs each command until the next one. In lockstep the gap is dt."""
        if t is None:
            return self.dt
        self._answers = [s for s in self._answers if 0.0 <= t - s <= _ANSWER_MEMORY_S] + [t]
        # plain floats: np.diff of a short list costs more than the loop (the same differences)
        longest = max((b - a for a, b in zip(self._answers, self._answers[1:])), default=0.0)
        return min(_MAX_AGE_S, longest) if longest > self.dt + 1e-6 else self.dt  # a tick's rounding: dt

    def _memory_s(self) -> float:
        """How long a command let out can still bound the base's speed (braking from the top speed)."""
        return self.hold + 1.0 / self.settings.monitor_decel

    def returns(self, scan: Scan, scan_pose: Pose | None, pose: Pose | None, tracks: Sequence[Track]) -> Returns:
        """The scan's returns around the axle at `pose`, each with how it may move (Returns)."""
        scan_pose = scan_pose or pose or Pose(0.0, 0.0, 0.0, scan.stamp)
        pose = pose or scan_pose
        seen = self._seen_scan(scan, scan_pose)
        points = to_frame(seen.world, pose)
        velocity, closing = self._motion(seen.world, tracks, scan.stamp, pose)
        age = min(_MAX_AGE_S, max(0.0, pose.stamp - scan.stamp))
        return Returns(points, velocity, closing, age, seen)

    def _seen_scan(self, scan: Scan, scan_pose: Pose) -> SeenScan:
        """The scan's returns in the odometry frame: the last step's when it checked this scan
        from an equal pose (a repeated scan), else placed anew and kept for the next steps."""
        if self._seen is None or not self._seen.shows(scan, scan_pose):
            self._seen = SeenScan(scan, scan_pose, scan_returns(scan, scan_pose)[0], self.objects)
        return self._seen

    def _motion(
        self, world: np.ndarray, tracks: Sequence[Track], stamp: float, pose: Pose
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each return's velocity (n, 2) in the frame of the axle at `pose` and its closing speed
        (n,): a track's velocity where it lies on one (closing 0), else still and closing at
        monitor_closing_speed. Without tracks (most steps) there is no velocity to rotate."""
        if not tracks:
            return np.zeros_like(world), np.full(len(world), float(self.settings.monitor_closing_speed))
        velocity = to_frame(track_velocities(world, tracks, stamp) + [pose.x, pose.y], pose)
        tracked = ~np.isnan(velocity[:, 0])
        closing = np.where(tracked, 0.0, self.settings.monitor_closing_speed)
        return np.where(tracked[:, None], velocity, 0.0), closing

    def _verdict(
        self,
        scan: Scan,
        v: float,
        w: float,
        scan_pose: Pose | None,
        pose: Pose | None,
        t: float | None,
        tracks: Sequence[Track],
    ) -> MonitorVerdict:
        if not self.settings.safety_monitor:
            return MonitorVerdict((v, w), ACTION_NONE, 1.0, 0.0)
        returns = self.returns(scan, scan_pose, pose, tracks)
        ranges = np.hypot(returns.points[:, 0], returns.points[:, 1])
        clearance = (float(ranges.min()) if len(ranges) else float(scan.range_max)) - self.radius
        if v == 0.0:  # turning in place: the circular footprint does not move
            return MonitorVerdict((v, w), ACTION_NONE, 1.0, clearance)
        stamp = pose.stamp if pose is not None else scan.stamp
        odometry_age = min(_MAX_AGE_S, max(0.0, t - stamp)) if t is not None else 0.0
        previous = self.base_speed(v, t)
        scale = self._largest_clear_scale(returns, v, w, previous, odometry_age)
        if scale >= 1.0:
            return MonitorVerdict((v, w), ACTION_NONE, 1.0, clearance)
        self.interventions += 1
        if scale * abs(v) < _CRAWL:
            return MonitorVerdict((0.0, w), ACTION_STOP, 0.0, clearance)
        return MonitorVerdict((v * scale, w * scale), ACTION_SLOW, scale, clearance)

    def _sweep(self, speed: float, previous: float, odometry_age: float) -> Sweep:
        committed_s = odometry_age + self.latency
        top = max(speed, previous)
        return Sweep(previous * committed_s, committed_s, speed, self.hold, top, self.settings.monitor_decel)

    def _largest_clear_scale(self, returns: Returns, v: float, w: float, previous: float, age: float) -> float:
        """The largest fraction of (v, w), at most 1, whose stopping path is clear of the returns:
        inverted in closed form when they are still, by bisection when they move (0: none is)."""
        full = self._sweep(abs(v), previous, age)
        free = free_length_moving(returns, v, w, full, self.keep)
        if free >= full.length:
            return 1.0
        if returns.still:
            return self.allowed_speed(free, full.committed, previous) / abs(v)

        def clear(scale: float) -> bool:
            sweep = self._sweep(scale * abs(v), previous, age)
            return free_length_moving(returns, v, w, sweep, self.keep) >= sweep.length

        low, high = 0.0, 1.0
        if not clear(low):
            return 0.0
        for _ in range(_SCALE_STEPS):
            middle = 0.5 * (low + high)
            low, high = (middle, high) if clear(middle) else (low, middle)
        return low
