"""The safety monitor counts time (robot_agent.safety_monitor, docs/safety_monitor.md): the motion
since the scan, the command latency and returns that close on the robot (a track's velocity, or
monitor_closing_speed head-on for an untracked return); and it still leaves a safe command alone.
The closed loop: two robots head on in a corridor, no barrier, the monitor, tb3_burger: no contact."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scans import scan_of, wall_ranges

from evaluation.episode import EpisodeSettings, run_episode
from robot_agent.observation import Pose, Scan
from robot_agent.safety_monitor import (
    ACTION_NONE,
    ACTION_SLOW,
    ACTION_STOP,
    ROBOT_RADIUS,
    SafetyMonitor,
    SafetyMonitorSettings,
    object_returns,
)
from robot_agent.scan_barrier import scan_returns
from robot_agent.tracker import Track, TrackerSettings, cluster_parts
from world_server.scenario import parse_scenario

torch.set_num_threads(1)

RAYS = 360
DT = 0.05
ANGLES = 2 * math.pi * np.arange(RAYS) / RAYS
KEEP = ROBOT_RADIUS + SafetyMonitorSettings().monitor_margin
STILL = {"monitor_closing_speed": 0.0}


def monitor(**changes) -> SafetyMonitor:
    return SafetyMonitor(SafetyMonitorSettings(**changes), DT)


def post(distance: float, stamp: float = 0.0, bearing: float = 0.0) -> Scan:
    """One return (a thin post) `distance` m from the sensor at `bearing`."""
    ranges = np.full(RAYS, np.inf)
    ranges[int(round(bearing / (2 * math.pi / RAYS))) % RAYS] = distance
    return scan_of(ranges, stamp)


def wall(distance: float, normal: float = 0.0, stamp: float = 0.0) -> Scan:
    return scan_of(wall_ranges(distance, ANGLES, normal), stamp)


def track_at(x: float, y: float, vx: float, vy: float, t: float = 0.0, radius: float = 0.02) -> Track:
    return Track(0, np.array([x, y, vx, vy]), np.eye(4), radius, t, t, updates=5, dynamic_updates=5)


def least_gap_to_a_moving_post(mon: SafetyMonitor, command, distance: float, closing: float) -> float:
    """Independently of the monitor: drive the command's stopping profile (latency at the previous
    speed 0, one period at v, braking at monitor_decel) in 0.1 ms steps on a straight line while a
    post starting `distance` m ahead closes at `closing` m/s; the least of (gap - keep)."""
    v = command[0]
    a, step = mon.settings.monitor_decel, 1e-4
    x, post_x, t, speed, least = 0.0, distance, 0.0, 0.0, math.inf
    while t < mon.latency + mon.dt + v / a + 1e-9:
        if t >= mon.latency:
            speed = v if t < mon.latency + mon.dt else max(0.0, speed - a * step)
        x += speed * step
        post_x -= closing * step
        t += step
        least = min(least, post_x - x - mon.keep)
    return least


def test_a_tracked_return_closing_head_on_stops_a_command_passed_were_it_still():
    distance = KEEP + 0.06  # the still stopping path of (0.22, 0) is 46 mm
    still = monitor(**STILL).check(post(distance), (0.22, 0.0))
    assert still.action == ACTION_NONE and still.command == (0.22, 0.0)
    closing = track_at(distance + 0.02, 0.0, -0.2, 0.0)
    verdict = monitor(**STILL).check(post(distance), (0.22, 0.0), tracks=[closing])
    assert verdict.action in (ACTION_SLOW, ACTION_STOP) and verdict.command[0] < 0.22
    assert least_gap_to_a_moving_post(monitor(), verdict.command, distance, 0.2) > -1e-3
    assert least_gap_to_a_moving_post(monitor(), (0.22, 0.0), distance, 0.2) < -0.03, "the command was unsafe"
    near = monitor(**STILL).check(post(KEEP + 0.015), (0.22, 0.0), tracks=[track_at(KEEP + 0.035, 0.0, -0.2, 0.0)])
    assert near.action == ACTION_STOP and near.command == (0.0, 0.0)
    away = monitor(**STILL).check(post(distance), (0.22, 0.0), tracks=[track_at(distance + 0.02, 0.0, 0.2, 0.0)])
    assert away.action == ACTION_NONE, "a track moving away closes on nothing"


def test_the_motion_since_the_scan_is_counted_the_wall_is_checked_where_it_is_now():
    then, now = Pose(0.0, 0.0, 0.0, 1.0), Pose(0.04, 0.0, 0.0, 1.0)  # moved 4 cm at the wall since its scan
    distance = KEEP + 0.14  # (0.22, 0) from standing with returns closing at 0.22 m/s: 0.106 m
    for changes in (STILL, {}):
        assert monitor(**changes).check(wall(distance, stamp=1.0), (0.22, 0.0), then, then).action == ACTION_NONE
        moved = monitor(**changes).check(wall(distance, stamp=1.0), (0.22, 0.0), then, now)
        fresh = monitor(**changes).check(wall(distance - 0.04, stamp=1.0), (0.22, 0.0), now, now)
        assert moved.command == pytest.approx(fresh.command, abs=1e-9) and moved.action == fresh.action
        assert moved.clearance_m == pytest.approx(distance - 0.04 - ROBOT_RADIUS, abs=1e-9)
    assert moved.action == ACTION_SLOW, "10 cm beyond the margin: too little for returns that close"


def test_an_older_scan_and_older_odometry_count_as_time_the_returns_close_and_the_base_moves():
    scan = wall(KEEP + 0.14, stamp=1.0)  # fresh, the command needs 0.106 m; 0.2 s later 44 mm more
    fresh = monitor().check(scan, (0.22, 0.0), Pose(0, 0, 0, 1.0), Pose(0, 0, 0, 1.0), t=1.0)
    old_scan = monitor().check(scan, (0.22, 0.0), Pose(0, 0, 0, 1.0), Pose(0, 0, 0, 1.2), t=1.2)
    assert fresh.action == ACTION_NONE and old_scan.action == ACTION_SLOW, "0.2 s of closing at 0.22: 44 mm"
    moving = monitor()
    moving.previous_v = 0.22
    late_odometry = moving.check(
        wall(KEEP + 0.125, stamp=1.0), (0.22, 0.0), Pose(0, 0, 0, 1.0), Pose(0, 0, 0, 1.0), 1.0
    )
    assert late_odometry.action == ACTION_NONE
    moving.previous_v = 0.22
    aged = moving.check(wall(KEEP + 0.125, stamp=1.0), (0.22, 0.0), Pose(0, 0, 0, 1.0), Pose(0, 0, 0, 1.0), 1.033)
    assert aged.action == ACTION_SLOW, "33 ms of odometry age at 0.22 m/s"
    assert SafetyMonitor(SafetyMonitorSettings(), DT, command_latency=0.1).latency == 0.1
    assert SafetyMonitor(SafetyMonitorSettings(), DT, command_latency=0.0).latency == 0.05


def test_a_base_told_to_stop_is_still_braking_from_its_speed_when_the_next_command_is_checked():
    mon = monitor()
    nothing = scan_of(np.full(RAYS, np.inf))
    assert mon.check(nothing, (0.22, 0.0), t=0.0).action == ACTION_NONE
    mon.check(nothing, (0.0, 0.0), t=0.05)  # the command stops the base, which brakes at 1 m/s^2 from 0.22
    scan = wall(KEEP + 0.07)  # enough for (0.1, 0) from standing (0.054 m), not from 0.17 m/s (0.087 m)
    assert mon.base_speed(0.1, 0.1) == pytest.approx(0.22 - 0.05 * 1.0)
    fresh = monitor().check(scan, (0.1, 0.0), t=0.1)
    assert mon.check(scan, (0.1, 0.0), t=0.1).command[0] < fresh.command[0], "it counts the base still moving"


@pytest.mark.parametrize("distance", [KEEP + 0.03, KEEP + 0.07, KEEP + 0.1])
def test_an_untracked_return_in_the_path_closes_head_on_at_the_fleets_top_speed(distance):
    """As a track of the fleet's top speed straight at the robot, on a straight path."""
    w = 0.0
    closing = monitor().check(post(distance), (0.22, w))
    as_track = monitor(**STILL).check(post(distance), (0.22, w), tracks=[track_at(distance + 0.01, 0.0, -0.22, 0.0)])
    assert closing.command == pytest.approx(as_track.command, abs=1e-9) and closing.action == as_track.action
    assert closing.action != ACTION_NONE
    assert monitor(**STILL).check(post(distance), (0.22, w)).command[0] >= closing.command[0]
    slower = monitor(monitor_closing_speed=0.1).check(post(distance), (0.22, w))
    assert closing.command[0] <= slower.command[0]


def test_a_return_beside_the_path_is_not_taken_to_close_on_it():
    for side in (math.pi / 2, -math.pi / 2):
        verdict = monitor().check(wall(KEEP + 0.02, side), (0.22, 0.0))  # a corridor's wall, 2 cm beyond the margin
        assert verdict.action == ACTION_NONE and verdict.command == (0.22, 0.0)


def disc(x: float, y: float, radius: float = ROBOT_RADIUS, stamp: float = 0.0) -> Scan:
    """The returns of a disc (another robot) centred at (x, y) in the sensor's frame."""
    centre = np.array([x, y])
    along = np.column_stack([np.cos(ANGLES), np.sin(ANGLES)]) @ centre
    chord = along**2 - centre @ centre + radius**2
    ranges = np.where((chord >= 0) & (along > 0), along - np.sqrt(np.maximum(chord, 0.0)), np.inf)
    return scan_of(ranges, stamp)


def test_another_robot_beside_the_path_may_close_from_the_side_a_wall_only_head_on():
    """Two robots crossing at an angle each see the other beside their path, not in it: an object's
    returns may close from any direction; a wall's at the same distance from the path do not."""
    lateral = KEEP + 0.03  # the surface 3 cm beyond the margin from the path's line
    beside = disc(0.15, lateral + ROBOT_RADIUS)
    assert object_returns(scan_returns(beside, Pose(0.0, 0.0, 0.0))[0], TrackerSettings()).all()
    crossing = monitor().check(beside, (0.22, 0.0))
    assert crossing.action != ACTION_NONE and crossing.command[0] < 0.22
    assert monitor(**STILL).check(beside, (0.22, 0.0)).action == ACTION_NONE, "still, it is out of the way"
    as_wall = SafetyMonitor(SafetyMonitorSettings(), DT, objects=TrackerSettings(track_max_radius=1e-3))
    assert as_wall.check(beside, (0.22, 0.0)).action == ACTION_NONE, "head-on only, it stays beside the path"
    assert monitor().check(wall(lateral, math.pi / 2), (0.22, 0.0)).action == ACTION_NONE
    assert monitor().check(disc(-0.15, lateral + ROBOT_RADIUS), (-0.22, 0.0)).action != ACTION_NONE
    assert monitor().check(beside, (-0.22, 0.0)).action == ACTION_NONE, "backing away from it is clear"


def test_object_returns_tells_a_wall_from_a_robot_beside_it():
    xs = np.linspace(-2.0, 2.0, 200)
    wall_points = np.column_stack([xs, np.full_like(xs, 0.5)])
    robot = 0.105 * np.column_stack([np.cos(np.linspace(3.5, 5.9, 12)), np.sin(np.linspace(3.5, 5.9, 12))])
    robot = robot + [0.5, -0.6]
    objects = object_returns(np.vstack([wall_points, robot]), TrackerSettings())
    assert not objects[:200].any() and objects[200:].all()
    assert object_returns(np.zeros((0, 2)), TrackerSettings()).shape == (0,)


def test_object_returns_is_the_per_cluster_definition():
    """All clusters at once give each return the verdict of its own cluster's centroid and reach,
    wrapped clusters (the last joined to the first) included."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        world = np.cumsum(rng.normal(size=(int(rng.integers(1, 300)), 2)) * rng.uniform(0.01, 0.3), axis=0)
        if rng.random() < 0.5:  # the last return next to the first: the scan wraps around
            world = np.vstack([world, world[:1] + 0.01])
        settings = TrackerSettings(track_max_radius=float(rng.uniform(0.05, 1.0)))
        expected = np.ones(len(world), dtype=bool)
        for part in cluster_parts(world, settings.track_cluster_gap):
            cluster = world[part]
            expected[part] = np.max(np.hypot(*(cluster - cluster.mean(axis=0)).T)) <= settings.track_max_radius
        assert np.array_equal(object_returns(world, settings), expected)


def test_a_kept_scan_gives_what_a_fresh_monitor_sees():
    """The monitor keeps the last scan's returns in the odometry frame (SafetyMonitor._seen_scan):
    over repeated scans, the same scan from another pose, another scan with the same stamp and
    an equal pose given anew, every step's returns are a fresh monitor's, bit for bit."""
    robot, room = disc(0.4, 0.1, stamp=1.0), wall(0.6, 0.3, stamp=1.0)  # the same stamp
    here, there = Pose(0.1, 0.0, 0.1, 1.0), Pose(0.3, 0.05, 0.4, 1.0)
    moved = Pose(0.12, 0.01, 0.12, 1.05)
    steps = [(robot, here), (robot, here), (robot, there), (room, there), (room, Pose(0.3, 0.05, 0.4, 1.0))]
    steps += [(robot, here), (robot, dataclasses.replace(here, x=0.1 + 1e-12))]
    kept = monitor()
    for scan, scan_pose in steps:
        for tracks in ((), (track_at(0.5, 0.1, -0.2, 0.0, t=1.0, radius=0.105),)):
            got, fresh = kept.returns(scan, scan_pose, moved, tracks), monitor().returns(scan, scan_pose, moved, tracks)
            for field in ("points", "velocity", "closing", "anywhere"):
                assert np.array_equal(getattr(got, field), getattr(fresh, field)), field
            assert got.anywhere is not None


#: Farthest a return can matter to a command of the Burger: its stopping path at 0.22 m/s after
#: the previous command at 0.22 (0.046 m + 0.011 m), the closing over 0.2 s of scan age and the
#: 0.37 s of the sweep (0.126 m), and the footprint.
FAR = KEEP + 0.057 + 0.22 * (0.2 + 0.37) + 0.01


@settings(max_examples=60, deadline=None)
@given(
    v=st.floats(-0.22, 0.22).filter(lambda v: abs(v) > 1e-3),
    w=st.floats(-2.84, 2.84),
    normal=st.floats(0.0, 2 * math.pi),
    distance=st.floats(FAR, 3.0),
    previous=st.floats(-0.22, 0.22),
)
def test_nothing_closing_and_far_leaves_the_command_unchanged(v, w, normal, distance, previous):
    mon = monitor()
    mon.previous_v = previous
    scan = wall(distance, normal, stamp=1.0)
    verdict = mon.check(scan, (v, w), Pose(0.0, 0.0, 0.0, 1.0), Pose(0.0, 0.0, 0.0, 1.2), t=1.2)
    assert verdict.action == ACTION_NONE and verdict.command == (v, w) and mon.interventions == 0


@settings(max_examples=40, deadline=None)
@given(
    v=st.floats(0.01, 0.22),
    distance=st.floats(KEEP + 0.001, 0.45),
    closing=st.floats(0.0, 0.22),
)
def test_the_command_it_lets_out_stops_clear_of_a_post_closing_head_on(v, distance, closing):
    mon = monitor(monitor_closing_speed=closing)
    verdict = mon.check(post(distance), (v, 0.0))
    if verdict.command[0] > 0:
        assert least_gap_to_a_moving_post(mon, verdict.command, distance, closing) > -1.5e-3


CORRIDOR = """
[world]
name = "corridor_head_on"
bounds = [-2.0, -1.7, 2.0, 1.7]
dt = 0.05
duration = 9.0
seed = 3
mode = "lockstep"
realism = "tb3_burger"

[[obstacles]]
shape = "box"
center = [0.0, 1.2]
size = [4.0, 1.0]

[[obstacles]]
shape = "box"
center = [0.0, -1.2]
size = [4.0, 1.0]

[[robots]]
name = "tb3_1"
start = [-1.2, 0.0, 0.0]
goal = [1.5, 0.0]

[[robots]]
name = "tb3_2"
start = [1.2, 0.02, 3.14159]
goal = [-1.5, 0.0]
"""


def test_two_robots_head_on_with_the_monitor_and_no_barrier_do_not_touch_under_tb3_burger():
    import tomllib

    scenario = parse_scenario(tomllib.loads(CORRIDOR))
    run = run_episode(scenario, "no_barrier:safety_monitor=true", EpisodeSettings(stall_s=2.0))
    assert run.metrics["collisions"] == 0, run.metrics
    assert run.metrics["min_clearance_robot_m"] > 0.0, run.metrics
    assert run.metrics["monitor_interventions"] > 0, "it was the monitor that held them apart"
    without = run_episode(scenario, "no_barrier:safety_monitor=true", overrides=STILL, until=9.0)
    assert without.metrics["collisions"] == 1, "returns taken as still: the robots touch"


CROSSING = (
    CORRIDOR.replace('name = "corridor_head_on"', 'name = "crossing_45"').split("[[obstacles]]")[0]
    + """
[[robots]]
name = "tb3_1"
start = [-1.5, 0.0, 0.0]
goal = [1.5, 0.0]

[[robots]]
name = "tb3_2"
start = [-1.0607, -1.0607, 0.7854]
goal = [1.0607, 1.0607]
"""
)


def test_two_robots_crossing_at_45_degrees_with_the_monitor_and_no_barrier_do_not_touch():
    """Each sees the other beside its path until they meet (swap32's contact, docs/safety_monitor.md):
    taken as a wall that only closes head-on, the other robot is let through to contact."""
    import tomllib

    scenario = parse_scenario(tomllib.loads(CROSSING.replace("duration = 9.0", "duration = 14.0")))
    run = run_episode(scenario, "no_barrier:safety_monitor=true", EpisodeSettings(stall_s=2.0))
    assert run.metrics["collisions"] == 0 and run.metrics["min_clearance_robot_m"] > 0.0, run.metrics
    walls = run_episode(scenario, "no_barrier:safety_monitor=true", overrides={"track_max_radius": 1e-3})
    assert walls.metrics["collisions"] == 1, walls.metrics


def test_a_missing_odometry_stamp_counts_as_half_a_second_not_as_the_whole_clock():
    """Pose's stamp defaults to 0: at t = 10 s that is not 10 s of driving, but the agent's stale limit."""
    scan = wall(KEEP + 0.3, stamp=10.0)
    unstamped, stale = monitor(), monitor()
    unstamped.previous_v = stale.previous_v = 0.1
    late = unstamped.check(scan, (0.1, 0.0), Pose(0, 0, 0), Pose(0, 0, 0), t=10.0)
    limit = stale.check(scan, (0.1, 0.0), Pose(0, 0, 0, 9.5), Pose(0, 0, 0, 9.5), t=10.0)
    assert late == limit and late.action == ACTION_NONE


def test_an_agent_that_answers_late_is_slowed_for_the_time_its_command_runs_on():
    """In realtime an overloaded agent answers every few ticks and the base keeps each command until
    the next: the monitor holds a command for the longest recent gap between answers, not for dt."""
    scan = wall(KEEP + 0.06, stamp=0.0)  # 0.22 m/s stops in 0.046 m held for dt, 0.079 m for 4 dt
    prompt, late = monitor(**STILL), monitor(**STILL)
    for k in range(5):  # answered every tick, and every fourth tick
        prompt.check(scan, (0.0, 0.0), t=DT * k)
        late.check(scan, (0.0, 0.0), t=4 * DT * k)
    assert prompt.hold == pytest.approx(DT) and late.hold == pytest.approx(4 * DT)
    on_time = prompt.check(scan, (0.22, 0.0), t=DT * 5).command[0]
    behind = late.check(scan, (0.22, 0.0), t=4 * DT * 5).command[0]
    assert on_time == 0.22 and 0.0 < behind < on_time
    # what it lets out stops clear of the wall when held for the 0.2 s gap, then braking (the
    # latency runs at the previous command's 0)
    a = late.settings.monitor_decel
    assert behind * 4 * DT + behind**2 / (2 * a) <= 0.06 + 1e-9
    # a gap older than a second no longer counts
    for k in range(1, 23):
        late.check(scan, (0.0, 0.0), t=4 * DT * 5 + DT * k)
    assert late.hold == pytest.approx(DT)
