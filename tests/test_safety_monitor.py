"""The safety monitor (robot_agent.safety_monitor): what it stops, slows and leaves alone, checked
against the geometry of walls and against an independent sweep of the footprint."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scans import wall_ranges

from robot_agent.methods import build_controller, method_settings
from robot_agent.observation import Pose, Scan
from robot_agent.safety_monitor import (
    ACTION_NONE,
    ACTION_SLOW,
    ACTION_STOP,
    ROBOT_RADIUS,
    Returns,
    SafetyMonitor,
    SafetyMonitorSettings,
    Sweep,
    free_length_moving,
)

RAYS = 360
DT = 0.05
ANGLES = -math.pi + 2 * math.pi / RAYS * np.arange(RAYS)
KEEP = ROBOT_RADIUS + SafetyMonitorSettings().monitor_margin  # what the footprint keeps from the axle


def scan_of(ranges, range_min: float = 0.12, range_max: float = 3.5) -> Scan:
    return Scan(np.asarray(ranges, dtype=float), -math.pi, 2 * math.pi / RAYS, range_min, range_max, 0.0)


def post_scan(bearing: float, distance: float) -> Scan:
    """One return (a thin post) at `distance` m from the axle in direction `bearing`."""
    ranges = np.full(RAYS, np.inf)
    ranges[int(round((bearing + math.pi) / (2 * math.pi / RAYS))) % RAYS] = distance
    return scan_of(ranges)


def wall_scan(normal_angle: float, distance: float) -> Scan:
    """A straight wall `distance` m from the axle, its nearest point in direction `normal_angle`."""
    return scan_of(wall_ranges(distance, ANGLES, normal_angle))


def monitor(**changes) -> SafetyMonitor:
    """A monitor in a still world (monitor_closing_speed 0) unless `changes` say otherwise: these
    tests check the sweep's geometry; tests/test_monitor_timing.py checks returns that close."""
    return SafetyMonitor(SafetyMonitorSettings(**{"monitor_closing_speed": 0.0, **changes}), DT)


def swept_gap(scan: Scan, command, mon: SafetyMonitor) -> float:
    """Independently of the monitor: Euler-integrate the command over its stopping length in 0.5 mm
    steps and return the least over the returns of (distance then) - min(keep, distance now)."""
    v, w = command
    if v == 0:
        return math.inf
    r = np.asarray(scan.ranges, dtype=float)
    ok = np.isfinite(r) & (r > 0)
    points = np.stack([r[ok] * np.cos(ANGLES[ok]), r[ok] * np.sin(ANGLES[ok])], axis=1)
    now = np.hypot(points[:, 0], points[:, 1])
    length = mon.stopping_length(abs(v))
    steps = max(1, int(length / 0.0005))
    x = y = theta = 0.0
    least = math.inf
    ds = length / steps
    for _ in range(steps):
        x += math.copysign(ds, v) * math.cos(theta)
        y += math.copysign(ds, v) * math.sin(theta)
        theta += w / abs(v) * ds
        gaps = np.hypot(points[:, 0] - x, points[:, 1] - y) - np.minimum(mon.keep, now)
        least = min(least, float(gaps.min()))
    return least


def test_a_command_straight_at_a_near_wall_is_stopped():
    mon = monitor()
    verdict = mon.check(wall_scan(0.0, KEEP - 0.005), (0.22, 0.0))
    assert verdict.action == ACTION_STOP and verdict.command == (0.0, 0.0) and verdict.scale == 0.0
    assert verdict.clearance_m == pytest.approx(KEEP - 0.005 - ROBOT_RADIUS, abs=1e-9)
    assert mon.interventions == 1


def test_a_stop_keeps_the_turn_so_a_robot_at_a_post_can_turn_away():
    verdict = monitor().check(post_scan(math.radians(30), ROBOT_RADIUS + 0.021), (0.05, -2.84))
    assert verdict.action == ACTION_STOP and verdict.command == (0.0, -2.84)


def test_the_previous_command_runs_on_for_the_latency():
    scan = wall_scan(0.0, KEEP + 0.03)
    fresh = monitor().check(scan, (0.2, 0.0))
    moving = monitor()
    moving.previous_v = 0.22  # it was driving at the wall: 11 mm more before the new command acts
    assert moving.committed_length(0.2) == pytest.approx(0.22 * 0.05)
    late = moving.check(scan, (0.2, 0.0))
    assert late.command[0] < fresh.command[0] <= 0.2
    reversing = monitor()
    reversing.previous_v = -0.2  # backing away from the wall: nothing is committed towards it
    assert reversing.committed_length(0.2) == 0.0


def test_a_command_at_a_wall_inside_its_stopping_path_is_slowed_to_what_can_stop_in_time():
    mon = monitor()
    scan = wall_scan(0.0, KEEP + 0.015)  # 15 mm beyond the margin; the full command needs 35 mm to stop
    assert mon.stopping_length(0.22) == pytest.approx(0.22 * 0.05 + 0.22**2 / 2)
    verdict = mon.check(scan, (0.22, 0.4))
    assert verdict.action == ACTION_SLOW and 0.2 < verdict.scale < 0.8
    v, w = verdict.command
    assert w / v == pytest.approx(0.4 / 0.22)  # the same arc, slower
    assert swept_gap(scan, verdict.command, mon) > -1e-3  # its stopping path keeps the margin
    assert swept_gap(scan, (0.22, 0.4), mon) < -5e-3  # the unscaled one did not


def test_a_wall_beyond_the_stopping_path_leaves_the_command_untouched():
    mon = monitor()
    verdict = mon.check(wall_scan(0.0, KEEP + 0.04), (0.22, 0.0))  # stops 5 mm short of the margin
    assert verdict.action == ACTION_NONE and verdict.command == (0.22, 0.0) and verdict.scale == 1.0
    assert mon.interventions == 0


def test_a_command_along_a_wall_to_the_side_is_untouched():
    mon = monitor()
    for side in (math.pi / 2, -math.pi / 2):
        verdict = mon.check(wall_scan(side, 0.3), (0.22, 0.0))
        assert verdict.action == ACTION_NONE and verdict.command == (0.22, 0.0)


def test_turning_in_place_next_to_a_wall_is_untouched():
    mon = monitor()
    verdict = mon.check(wall_scan(0.0, ROBOT_RADIUS + 0.01), (0.0, 2.84))  # inside the margin
    assert verdict.action == ACTION_NONE and verdict.command == (0.0, 2.84)


def test_inside_the_margin_moving_away_is_allowed_and_moving_closer_is_not():
    mon = monitor()
    scan = wall_scan(0.0, ROBOT_RADIUS + 0.01)
    assert mon.check(scan, (-0.1, 0.0)).action == ACTION_NONE
    assert mon.check(scan, (0.05, 0.0)).action == ACTION_STOP


def test_nan_zero_and_negative_readings_are_skipped_and_an_empty_scan_lets_everything_through():
    mon = monitor()
    ranges = np.array(wall_scan(0.0, KEEP - 0.005).ranges)
    ranges[np.isfinite(ranges)] = np.nan  # the whole wall unreadable
    verdict = mon.check(scan_of(ranges), (0.22, 0.0))
    assert verdict.action == ACTION_NONE and verdict.clearance_m == pytest.approx(3.5 - ROBOT_RADIUS)
    bad = np.full(RAYS, np.inf)
    bad[RAYS // 2 - 5 : RAYS // 2 + 5] = [0.0, -0.1, np.nan, 0.0, -1.0, np.nan, 0.0, -0.2, np.nan, 0.0]
    assert mon.check(scan_of(bad), (0.22, 0.0)).action == ACTION_NONE
    assert mon.check(scan_of(np.zeros(0)), (0.22, 0.0)).action == ACTION_NONE


def test_too_close_readings_count_as_a_return_at_range_min():
    mon = monitor()
    ranges = np.full(RAYS, np.inf)
    ranges[RAYS // 2] = -np.inf  # straight ahead, closer than the sensor measures
    verdict = mon.check(scan_of(ranges), (0.1, 0.0))
    assert verdict.action == ACTION_STOP
    assert verdict.clearance_m == pytest.approx(0.12 - ROBOT_RADIUS)


def test_off_it_passes_every_command_through():
    mon = monitor(safety_monitor=False)
    assert mon.check(wall_scan(0.0, 0.11), (0.22, 0.0)).command == (0.22, 0.0)
    assert mon.interventions == 0


@settings(max_examples=60, deadline=None)
@given(
    v=st.floats(-0.22, 0.22).filter(lambda v: abs(v) > 1e-3),
    w=st.floats(-2.84, 2.84),
    normal=st.floats(-math.pi, math.pi),
    distance=st.floats(ROBOT_RADIUS + 0.001, 0.4),
    post=st.booleans(),
)
def test_the_command_it_lets_out_keeps_the_margin_and_a_safe_one_is_left_alone(v, w, normal, distance, post):
    mon = monitor()
    scan = post_scan(normal, distance) if post else wall_scan(normal, distance)
    safe = swept_gap(scan, (v, w), mon) > 1e-3  # computed independently, before the monitor
    verdict = mon.check(scan, (v, w))
    assert swept_gap(scan, verdict.command, mon) > -1e-3
    if safe:
        assert verdict.action == ACTION_NONE
    if verdict.action == ACTION_NONE:
        assert verdict.command == (v, w)
    elif verdict.action == ACTION_STOP:
        assert verdict.command == (0.0, w)
    else:
        assert 0.0 < verdict.scale < 1.0
        assert verdict.command == pytest.approx((v * verdict.scale, w * verdict.scale))


def test_the_methods_run_it_except_paper_and_no_barrier_and_a_variant_turns_it_on():
    on = {m: method_settings(m).monitor.safety_monitor for m in ("nmpc_lbf", "scan_cbf", "dwa", "paper", "no_barrier")}
    assert on == {"nmpc_lbf": True, "scan_cbf": True, "dwa": True, "paper": False, "no_barrier": False}
    assert method_settings("no_barrier", {"safety_monitor": "true"}).monitor.safety_monitor is True


def test_a_controller_step_reports_what_the_monitor_did_in_its_diagnostics():
    controller = build_controller("no_barrier", {"safety_monitor": True}, goal=(2.0, 0.0))
    try:
        result = controller.step(wall_scan(0.0, KEEP - 0.005), Pose(0.0, 0.0, 0.0, 0.0))
    finally:
        controller.close()
    d = result.diagnostics
    assert d.monitor_action == ACTION_STOP and result.command[0] == 0.0
    assert d.monitor_scale == 0.0 and d.monitor_interventions_total == 1
    assert d.monitor_clearance_m == pytest.approx(KEEP - 0.005 - ROBOT_RADIUS, abs=1e-6)
    assert d.solver_success  # the NMPC did solve: the stop is the monitor's


def test_the_dwa_controller_runs_it_and_its_window_follows_the_command_sent():
    # the DWA keeps 1 mm from a wall 0.2 m ahead, the monitor 9.4 cm: it slows or stops what the DWA chose
    controller = build_controller("dwa", {"dwa_safety_margin": 0.001, "monitor_margin": 0.094}, goal=(2.0, 0.0))
    result = controller.step(wall_scan(0.0, 0.2), Pose(0.0, 0.0, 0.0, 0.0))
    d = result.diagnostics
    assert d.monitor_clearance_m == pytest.approx(0.2 - ROBOT_RADIUS, abs=1e-6)
    assert d.monitor_action in (ACTION_SLOW, ACTION_STOP) and d.monitor_interventions_total == 1
    assert controller._twist == result.command


@pytest.mark.parametrize("previous", [0.0, 0.1, 0.22])
def test_a_base_slowing_down_brakes_from_its_speed_now_and_allowed_speed_inverts_the_stopping_length(previous):
    mon = SafetyMonitor(SafetyMonitorSettings(), 0.05)
    a = mon.settings.monitor_decel
    assert mon.stopping_length(0.05, 0.0, 0.22) == pytest.approx(0.05 * 0.05 + 0.22**2 / (2 * a))
    for length in (0.005, 0.02, 0.03, 0.05, 0.1):
        speed = mon.allowed_speed(length, 0.0, previous)
        if speed > 0:
            assert mon.stopping_length(speed, 0.0, previous) == pytest.approx(length, abs=1e-12)
        else:
            assert mon.stopping_length(0.0, 0.0, previous) >= length - 1e-12, "not even braking now fits"


class _MovingOracle(Returns):
    """Returns that claim to move, so that free_length_moving takes its general path: the oracle
    for its shortcut when nothing moves."""

    @property
    def still(self) -> bool:
        return False


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    v=st.sampled_from([0.22, 0.11, -0.22, -0.11, 0.05]),
    w=st.sampled_from([0.0, 0.35, -0.7, 1.4, -2.84]),
    length=st.floats(0.01, 1.0),
    age=st.floats(0.0, 0.3),
)
def test_free_length_of_still_returns_is_the_general_answer_to_the_bit(seed, v, w, length, age):
    """Nothing moving, each return stays where it is at every path sample: the shortcut must give
    what the general computation (each return moved by 0 m per sample) gives."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 200))
    points = rng.uniform(-1.2, 1.2, size=(n, 2))
    points[rng.random(n) < 0.1] *= 0.1  # some right at the footprint
    zeros = np.zeros(n)
    still = Returns(points, np.zeros((n, 2)), zeros, age)
    sweep = Sweep(0.0, 0.0, 1.0, length, 0.0, 1.0)
    assert still.still
    answer = free_length_moving(still, v, w, sweep, 0.125)
    assert answer == free_length_moving(_MovingOracle(points, np.zeros((n, 2)), zeros, age), v, w, sweep, 0.125)
