"""A recording decoded into what the report needs: trajectories, commands, diagnostics, events, scene.

Only the keys the report uses are decoded (scans and plans are skipped); a message that does not
decode is counted in `undecodable`, never fatal. Times are simulation seconds (header stamps)
unless named `log_*` (receive time, ns).
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nmpc_lbf.wire.codec import decode_recorded
from nmpc_lbf.wire.keys import CLOCK, WORLD_EVENTS, WORLD_MARKERS, contract_key, robot_of_key
from nmpc_log.mcap_io import header_stamp_ns, iter_messages
from nmpc_log.scene import Scene, marker_stamp

log = logging.getLogger("report")

DIAGNOSTIC_FIELDS = (
    "step",
    "step_ms",
    "solve_ms",
    "train_ms",
    "sample_ms",
    "solver_success",
    "fallbacks_total",
    "solver_failures_total",
    "goal_distance_m",
    "min_predicted_h",
    "monitor_interventions_total",
)
#: The safety monitor's actions as numbers in RunData.monitor_actions.
MONITOR_ACTIONS = {"slow": 1, "stop": 2}


@dataclass
class Trajectory:
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=1)


@dataclass(frozen=True)
class Event:
    t: float
    kind: str
    robot: str
    other: str
    x: float
    y: float
    detail: str


@dataclass(frozen=True)
class Barrier:
    t: float
    layer_sizes: tuple[int, ...]
    weights: np.ndarray
    input_offset: np.ndarray
    input_scale: float


@dataclass
class RunData:
    path: Path
    ground_truth: dict[str, Trajectory] = field(default_factory=dict)
    commands: dict[str, np.ndarray] = field(default_factory=dict)  # (N, 3): t, v, w
    diagnostics: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # field -> (N,)
    fallback_kinds: dict[str, Counter] = field(default_factory=dict)
    monitor_actions: dict[str, np.ndarray] = field(default_factory=dict)  # (N, 3): t, 1 slow | 2 stop, scale
    barriers: dict[str, list[Barrier]] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)
    scenes: list[tuple[float, Scene]] = field(default_factory=list)  # (stamp, scene), stamps ascending
    goal_poses: dict[str, tuple[float, float]] = field(default_factory=dict)
    subgoals: dict[str, np.ndarray] = field(default_factory=dict)  # (N, 3): t, x, y of nmpc/subgoal
    local_paths: dict[str, list[tuple[float, np.ndarray]]] = field(
        default_factory=dict
    )  # (t, (N, 2)) per nmpc/local_path
    tracks: dict[str, np.ndarray] = field(default_factory=dict)  # (N, 7): t, id, x, y, vx, vy, radius
    clock: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2): sim t s, log time ns; log order
    sim_time_max: float | None = None
    log_start: int | None = None
    log_end: int | None = None
    messages: int = 0
    undecodable: Counter = field(default_factory=Counter)

    @property
    def scene(self) -> Scene:
        """The last known scene (obstacles and goals), empty without markers."""
        return self.scenes[-1][1] if self.scenes else Scene()

    def scene_indices(self, t: np.ndarray) -> np.ndarray:
        """Index into `scenes` of the marker array nearest in time to each of the times `t`."""
        stamps = np.array([s for s, _ in self.scenes])
        after = np.clip(np.searchsorted(stamps, t), 0, len(stamps) - 1)
        before = np.clip(after - 1, 0, len(stamps) - 1)
        return np.where(np.abs(stamps[before] - t) <= np.abs(stamps[after] - t), before, after)

    def scene_at(self, t: float) -> Scene:
        """The scene of the marker array nearest in time to t (empty without markers)."""
        if not self.scenes:
            return Scene()
        return self.scenes[int(self.scene_indices(np.array([t]))[0])][1]

    def world_started(self) -> dict:
        """Fields of the world_started event's detail: a JSON object, `k=v` pairs, or a bare scenario name."""
        for event in self.events:
            if event.kind == "world_started":
                return parse_detail(event.detail)
        return {}

    @property
    def robots(self) -> list[str]:
        names = set(self.ground_truth) | set(self.diagnostics) | set(self.scene.goals) | set(self.commands)
        names |= {e.robot for e in self.events if e.robot and e.kind in ("goal_reached", "collision", "agent_up")}
        return sorted(names)

    def goal(self, robot: str) -> tuple[float, float] | None:
        return self.scene.goals.get(robot) or self.goal_poses.get(robot)


MODES = ("lockstep", "realtime")


def parse_detail(detail: str) -> dict:
    """world_started's detail as a dict. The world sends "<scenario> <mode>" (world_server.server);
    `key=value` words (e.g. `e_ref=0.1`) may be mixed in, and a JSON object is read too."""
    detail = detail.strip()
    if not detail:
        return {}
    if detail.startswith("{"):
        try:
            value = json.loads(detail)
            return value if isinstance(value, dict) else {}
        except json.JSONDecodeError:
            return {}
    info: dict = {}
    positional = []
    for word in detail.replace(",", " ").split():
        key, eq, value = word.partition("=")
        if eq and key:
            info[key] = value
        else:
            positional.append(word)
    modes = [w for w in positional if w in MODES]
    names = [w for w in positional if w not in MODES]
    if names and "scenario" not in info:
        info["scenario"] = names[0]
    if modes and "mode" not in info:
        info["mode"] = modes[0]
    return info


def _track_rows(msg) -> list[tuple]:
    """(t, id, x, y, vx, vy, radius) per track of an nmpc/tracks MarkerArray: its "tracks" cylinder
    (diameter = scale.x) with the end of its "velocities" arrow (the position 1 s ahead)."""
    arrows = {m.id: m.points for m in msg.markers if m.ns == "velocities" and len(m.points) == 2}
    rows = []
    for m in msg.markers:
        if m.ns == "tracks" and m.id in arrows:
            start, end = arrows[m.id]
            t = _seconds(m.header.stamp)
            rows.append((t, m.id, start.x, start.y, end.x - start.x, end.y - start.y, m.scale.x / 2))
    return rows


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def load_run(path: str | Path) -> RunData:
    """Decode a recording (complete or cut short) into a RunData."""
    run = RunData(Path(path))
    poses: dict[str, list] = defaultdict(list)
    commands: dict[str, list] = defaultdict(list)
    diags: dict[str, list] = defaultdict(list)
    fallbacks: dict[str, Counter] = defaultdict(Counter)
    monitor: dict[str, list] = defaultdict(list)
    subgoals: dict[str, list] = defaultdict(list)
    tracks: dict[str, list] = {}
    marker_arrays = []
    clock = []
    sim_max = -math.inf
    for m in iter_messages(path, log_time_order=False):
        run.messages += 1
        run.log_start = m.log_time if run.log_start is None else min(run.log_start, m.log_time)
        run.log_end = m.log_time if run.log_end is None else max(run.log_end, m.log_time)
        if m.typename is None:
            continue
        key = contract_key(m.key) or m.key  # without a --key-prefix: fleet/tb3_1/scan is tb3_1/scan
        if key == CLOCK:
            stamp = header_stamp_ns(m.data, m.typename)
            if stamp is not None:
                sim_max = max(sim_max, stamp * 1e-9)
                clock.append((m.log_time, stamp * 1e-9))
            continue
        robot = robot_of_key(key)
        suffix = key.partition("/")[2] if robot else key
        if robot is None and key not in (WORLD_EVENTS, WORLD_MARKERS):
            continue
        if robot is not None and suffix not in (
            "ground_truth",
            "cmd_vel",
            "nmpc/diagnostics",
            "nmpc/barrier",
            "goal_pose",
            "nmpc/subgoal",
            "nmpc/local_path",
            "nmpc/tracks",
        ):
            continue
        try:
            msg = decode_recorded(m.data, m.typename, m.schema)
        except Exception:  # a publisher that sent bad bytes: count, go on
            run.undecodable[m.key] += 1
            continue
        if key == WORLD_EVENTS:
            run.events.append(
                Event(_seconds(msg.header.stamp), msg.kind, msg.robot, msg.other, msg.x, msg.y, msg.detail)
            )
        elif key == WORLD_MARKERS:
            marker_arrays.append(msg)
        elif suffix == "ground_truth":
            p = msg.pose.pose
            t = _seconds(msg.header.stamp)
            poses[robot].append((t, p.position.x, p.position.y, _yaw(p.orientation)))
            sim_max = max(sim_max, t)
        elif suffix == "cmd_vel":
            if hasattr(msg, "header"):
                commands[robot].append((_seconds(msg.header.stamp), msg.twist.linear.x, msg.twist.angular.z))
            else:  # a Twist (--cmd-vel-type twist): the recorder's publish time is the clock it came at
                commands[robot].append((m.publish_time * 1e-9, msg.linear.x, msg.angular.z))
        elif suffix == "nmpc/diagnostics":
            diags[robot].append(tuple(getattr(msg, f, 0) for f in DIAGNOSTIC_FIELDS))  # older recordings lack some
            action = MONITOR_ACTIONS.get(getattr(msg, "monitor_action", ""))
            if action:
                monitor[robot].append((_seconds(msg.header.stamp), action, msg.monitor_scale))
            if msg.fallback:
                fallbacks[robot][msg.fallback] += 1
        elif suffix == "nmpc/barrier":
            run.barriers.setdefault(robot, []).append(
                Barrier(
                    _seconds(msg.header.stamp),
                    tuple(int(n) for n in msg.layer_sizes),
                    np.asarray(msg.weights, dtype=np.float64),
                    np.asarray(msg.input_offset, dtype=np.float64),
                    float(msg.input_scale),
                )
            )
        elif suffix == "goal_pose":
            run.goal_poses[robot] = (msg.pose.position.x, msg.pose.position.y)
        elif suffix == "nmpc/subgoal":
            subgoals[robot].append((_seconds(msg.header.stamp), msg.point.x, msg.point.y))
        elif suffix == "nmpc/local_path":
            path = np.array([(p.pose.position.x, p.pose.position.y) for p in msg.poses], dtype=float).reshape(-1, 2)
            run.local_paths.setdefault(robot, []).append((_seconds(msg.header.stamp), path))
        elif suffix == "nmpc/tracks":
            tracks.setdefault(robot, []).extend(_track_rows(msg))
    for robot, rows in poses.items():
        a = np.array(sorted(rows))
        run.ground_truth[robot] = Trajectory(a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    for robot, rows in commands.items():
        run.commands[robot] = np.array(sorted(rows), dtype=float).reshape(-1, 3)
    for robot, rows in monitor.items():
        run.monitor_actions[robot] = np.array(sorted(rows), dtype=float).reshape(-1, 3)
    for robot, rows in subgoals.items():
        run.subgoals[robot] = np.array(sorted(rows), dtype=float).reshape(-1, 3)
    for robot in run.local_paths:
        run.local_paths[robot].sort(key=lambda item: item[0])
    for robot, rows in tracks.items():
        run.tracks[robot] = np.array(sorted(rows), dtype=float).reshape(-1, 7)
    for robot, rows in diags.items():
        columns = list(zip(*rows))
        run.diagnostics[robot] = {f: np.asarray(c, dtype=float) for f, c in zip(DIAGNOSTIC_FIELDS, columns)}
    run.fallback_kinds = dict(fallbacks)
    run.clock = np.array([(t, log_ns) for log_ns, t in sorted(clock)], dtype=float).reshape(-1, 2)
    for robot in run.barriers:
        run.barriers[robot].sort(key=lambda b: b.t)
    run.events.sort(key=lambda e: e.t)
    scene = Scene()
    for array in marker_arrays:
        stamp = marker_stamp(array)
        scene = scene.copy()
        scene.apply(array)
        t = stamp if stamp is not None else (run.scenes[-1][0] if run.scenes else 0.0)
        if run.scenes and run.scenes[-1][0] >= t:
            run.scenes[-1] = (run.scenes[-1][0], scene)
        else:
            run.scenes.append((t, scene))
    if run.undecodable:
        log.warning("messages that did not decode: %s", dict(run.undecodable))
    events_max = max((e.t for e in run.events), default=-math.inf)
    sim_max = max(sim_max, events_max)
    run.sim_time_max = sim_max if math.isfinite(sim_max) else None
    return run
