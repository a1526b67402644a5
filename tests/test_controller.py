"""The Controller's contract: start-up hold, finite commands under garbage, diagnostics that fit
the wire message, and settings that come from one place (dataclasses -> CLI and overrides)."""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import pytest
import torch
from scans import ray_angles, scan_of, wall_ranges

from nmpc_lbf.wire import codec
from robot_agent.controller import Controller
from robot_agent.observation import Pose, Scan
from robot_agent.settings import ControllerSettings
from robot_agent.settings_cli import add_settings_arguments, settings_from_args, settings_from_overrides
from robot_agent.settings_error import SettingsError
from robot_agent.step_result import Diagnostics

torch.set_num_threads(1)


def ring_scan(radius=1.0, rays=360, stamp=0.0) -> Scan:
    return scan_of(np.full(rays, radius), stamp, dtype=np.float32)


def test_diagnostics_fields_are_the_wire_message_fields():
    cls = codec.msg_class("nmpc_lbf_msgs/msg/NmpcDiagnostics")
    wire = [f.name for f in dataclasses.fields(cls) if f.name not in ("header", "__msgtype__")]
    assert [f.name for f in dataclasses.fields(Diagnostics)] == wire


def test_robot_holds_still_while_learning_then_moves_and_encodes():
    controller = Controller(ControllerSettings(), goal=(0.4, 0.0))
    phases, commands = [], []
    for k in range(60):
        result = controller.step(ring_scan(stamp=0.05 * k), Pose(0.0, 0.0, 0.0, 0.05 * k))
        phases.append(result.diagnostics.phase)
        commands.append(result.command)
        assert result.plan.shape == (21, 3) and np.all(np.isfinite(result.plan))
        if result.diagnostics.phase == "navigating":
            break
    assert phases[0] == "learning" and commands[0] == (0.0, 0.0)
    assert all(c == (0.0, 0.0) for p, c in zip(phases, commands) if p == "learning")
    assert phases[-1] == "navigating", f"never trusted the barrier: {phases[-3:]}"
    assert commands[-1][0] > 0.0  # towards the goal, free space ahead
    d = result.diagnostics
    cls = codec.msg_class("nmpc_lbf_msgs/msg/NmpcDiagnostics")
    msg = cls(header=codec.header(0.05 * k, "tb3_1/base_link"), **dataclasses.asdict(d))
    decoded = codec.decode(codec.encode(msg, "nmpc_lbf_msgs/msg/NmpcDiagnostics"), "nmpc_lbf_msgs/msg/NmpcDiagnostics")
    assert decoded.phase == "navigating" and decoded.barrier_trusted
    assert all(math.isfinite(v) for v in dataclasses.asdict(d).values() if isinstance(v, float))
    controller.close()


@pytest.mark.parametrize(
    "ranges",
    [np.full(360, np.inf), np.full(360, -np.inf), np.full(360, np.nan), np.zeros(360), np.full(7, 0.5)],
    ids=["all_inf", "all_too_close", "all_nan", "all_zero", "seven_rays"],
)
def test_garbage_scans_give_finite_commands(ranges):
    controller = Controller(ControllerSettings(), goal=(1.0, 1.0))
    for k in range(5):
        result = controller.step(scan_of(ranges, 0.05 * k, dtype=np.float32), Pose(0.0, 0.0, 0.0, 0.05 * k))
        v, w = result.command
        assert math.isfinite(v) and math.isfinite(w) and abs(v) <= 0.22 and abs(w) <= 2.84
        assert np.all(np.isfinite(result.plan))


def test_a_few_nan_rays_are_skipped_and_the_robot_still_learns_and_drives():
    """Some drivers report a few NaN rays in every scan (the node keeps them, see scan_from_msg):
    every 7th ray NaN, the barrier is still learned and the robot drives toward its free goal."""
    ranges = np.full(360, 1.0)
    ranges[::7] = np.nan
    controller = Controller(ControllerSettings(), goal=(0.4, 0.0))
    for k in range(60):
        result = controller.step(scan_of(ranges, 0.05 * k, dtype=np.float32), Pose(0.0, 0.0, 0.0, 0.05 * k))
        controller.learn()
        if result.diagnostics.phase == "navigating":
            break
    assert result.diagnostics.phase == "navigating" and result.command[0] > 0.0
    assert np.all(np.isfinite(result.plan))
    controller.close()


def test_nan_pose_and_bad_goal_are_rejected_clearly():
    controller = Controller(ControllerSettings())
    with pytest.raises(ValueError, match="pose must be finite"):
        controller.step(ring_scan(), Pose(float("nan"), 0.0, 0.0))
    with pytest.raises(ValueError, match="goal"):
        controller.set_goal((1.0, float("inf")))
    result = controller.step(ring_scan(), Pose(0.0, 0.0, 0.0))
    assert result.diagnostics.phase == "idle" and result.command == (0.0, 0.0)


def test_settings_overrides_and_command_line_share_the_defaults():
    settings = settings_from_overrides({"horizon": 15, "gamma": "0.2", "labeling": "paper", "epochs": 10})
    assert settings.nmpc.horizon == 15 and settings.nmpc.gamma == 0.2
    assert settings.sampling.labeling == "paper" and settings.barrier.epochs == 10
    assert settings_from_overrides({}) == ControllerSettings()

    with pytest.raises(SettingsError, match="horizn"):
        settings_from_overrides({"horizn": 20})
    with pytest.raises(SettingsError, match="horizon"):
        settings_from_overrides({"horizon": "many"})
    with pytest.raises(SettingsError, match="gamma"):
        settings_from_overrides({"gamma": 3.0})
    with pytest.raises(SettingsError, match="q_weights"):
        settings_from_overrides({"q_weights": [1.0, 2.0]})

    parser = argparse.ArgumentParser()
    add_settings_arguments(parser)
    args = parser.parse_args(["--horizon", "12", "--q-weights", "1,2,3", "--barrier-condition", "false"])
    parsed = settings_from_args(args)
    assert parsed.nmpc.horizon == 12 and parsed.nmpc.q_weights == (1.0, 2.0, 3.0)
    assert parsed.nmpc.barrier_condition is False
    assert settings_from_args(parser.parse_args([])) == ControllerSettings()


def test_axle_within_reached_radius_holds_still():
    controller = Controller(ControllerSettings(), goal=(0.03, 0.0))
    for k in range(60):
        result = controller.step(ring_scan(stamp=0.05 * k), Pose(0.0, 0.0, 1.0, 0.05 * k))
        controller.learn()
        if result.diagnostics.phase != "learning":
            break
    assert result.diagnostics.phase == "reached" and result.command == (0.0, 0.0)
    assert result.diagnostics.goal_distance_m == pytest.approx(0.03)
    assert 0.0 < result.diagnostics.barrier_age_s <= 0.1 + 1e-9  # the previous scan's barrier


def drive_euler_unicycle_in_open_ring(controller: Controller, seconds: float) -> float | None:
    """Unicycle closed loop in an open ring (3 m all round) from (0, 0, 0): the simulated time at
    which the controller says "reached", or None."""
    x = y = theta = 0.0
    dt = controller.settings.nmpc.dt
    for k in range(int(seconds / dt)):
        result = controller.step(ring_scan(3.0, stamp=dt * k), Pose(x, y, theta, dt * k))
        controller.learn()
        if result.diagnostics.phase == "reached":
            return dt * k
        v, w = result.command
        x, y, theta = x + v * math.cos(theta) * dt, y + v * math.sin(theta) * dt, theta + w * dt
    return None


def test_goal_beside_the_robot_is_reached_by_turning_onto_it():
    """A goal 0.4 m to the robot's right: the look-ahead point's cost alone barely pays for the turn
    (measured 9.8 s, with the start-up hold); the goal alignment turns the robot's axis onto it."""
    aligned = drive_euler_unicycle_in_open_ring(Controller(settings_from_overrides({}), goal=(0.0, -0.4)), 4.0)
    unaligned = drive_euler_unicycle_in_open_ring(
        Controller(settings_from_overrides({"goal_align_weight": 0.0}), goal=(0.0, -0.4)), 4.0
    )
    assert aligned is not None and unaligned is None


def test_goal_alignment_faces_the_goal_or_backs_in_only_near_it():
    goal = (0.0, 0.3)
    shaper = Controller(ControllerSettings(), goal=goal).shaper
    axle = np.array([0.0, 0.0, 0.0])
    reference, weight = shaper.reference(axle, goal)
    assert weight == ControllerSettings().goal_align_weight and reference[2] == pytest.approx(math.pi / 2)
    assert reference[:2] == pytest.approx([0.0, 0.3 + ControllerSettings().nmpc.lookahead])
    behind = shaper.reference(np.array([0.3, 0.3, 0.2]), goal)  # goal at pi: reverse onto it
    assert behind[1] > 0 and behind[0][2] == pytest.approx(0.0)
    assert shaper.reference(np.array([0.0, -1.0, 0.0]), goal)[1] == 0.0  # beyond goal_align_radius
    assert shaper.reference(np.array([0.0, 0.25, 0.0]), goal)[1] == 0.0  # within e_ref
    assert shaper.reference(axle, goal, (1.0, 1.0))[1] == 0.0  # a subgoal: no heading
    forward_only = Controller(settings_from_overrides({"allow_reverse": False}), goal=goal).shaper
    assert forward_only.reference(np.array([0.3, 0.3, 0.2]), goal)[0][2] == pytest.approx(math.pi)


def wall_ahead_scan(wall_x: float, stamp: float) -> Scan:
    """360 rays from the origin, heading +x, against a long wall x = wall_x (nothing else in 3.5 m)."""
    return scan_of(wall_ranges(wall_x, ray_angles()), stamp, dtype=np.float32)


def test_a_robot_standing_against_a_wall_backs_up_after_stall_backup_s_and_not_before():
    """Held at the origin 0.27 m from a wall, the goal behind it: h at p is near 0 and the robot does
    not move. stall_backup_s 3 s after it started navigating, it backs up (v < 0) once; with 0 (the
    paper's) it never does."""
    for backup in (3.0, 0.0):
        controller = Controller(settings_from_overrides({"stall_backup_s": backup}), goal=(2.0, 0.0))
        dt, started, triggered = controller.settings.nmpc.dt, None, None
        for k in range(int(8.0 / dt)):
            result = controller.step(wall_ahead_scan(0.27, dt * k), Pose(0.0, 0.0, 0.0, dt * k))
            controller.learn()
            if result.diagnostics.phase == "navigating" and started is None:
                started = dt * k
            if controller.backups and triggered is None:
                triggered = dt * k
                assert result.command[0] < 0.0  # backing away from the wall
        assert started is not None, "the barrier was never trusted"
        if backup:
            assert controller.backups == 1 and triggered == pytest.approx(started + backup, abs=2 * dt)
        else:
            assert controller.backups == 0
        controller.close()


class _SlopedBarrier:
    """A stand-in barrier h = 0.3 x - 0.4 y + c (slope (0.3, -0.4), unit (0.6, -0.8)); flat if zero."""

    def __init__(self, slope):
        self.slope = np.asarray(slope, dtype=float)

    def evaluate(self, params, points):
        return np.asarray(points) @ self.slope + 0.01


class _FlatBarrier:
    """A stand-in barrier with the same value h everywhere."""

    def __init__(self, h: float):
        self.h = h

    def evaluate(self, params, points):
        return np.full(len(points), self.h)


def test_a_back_up_goes_up_the_barrier_slope_and_straight_back_where_it_is_flat():
    """Straight back was blocked by the door post behind a robot stuck at its corner
    (doorway/001/p0): a back-up heads away from what the robot is pressed against."""
    controller = Controller(goal=(2.0, 0.0))
    try:
        shaper = controller.shaper
        axle, state = np.array([1.0, 1.0, 0.5]), np.array([1.05, 1.0, 0.5])
        shaper.model = _SlopedBarrier((0.3, -0.4))
        np.testing.assert_allclose(shaper._away(axle, state, None), [0.6, -0.8], atol=1e-9)
        shaper.model = _SlopedBarrier((0.0, 0.0))
        np.testing.assert_allclose(shaper._away(axle, state, None), [-math.cos(0.5), -math.sin(0.5)], atol=1e-12)
    finally:
        controller.close()


def test_a_robot_standing_still_far_from_its_barrier_backs_up_then_faces_its_subgoal():
    """A robot standing still with h at p well above 0 and no track near is stuck all the same (it
    swung between a reverse and a forward plan at a door post's end, h 0.12-0.17, robust
    doorway/000/p0 with "lm"): it backs up after stall_backup_s. Once the back-up ends, for TURN_S
    the reference is the subgoal with the heading facing it (weight TURN_WEIGHT); then as before.
    A moving track near keeps it waiting."""
    from robot_agent.reference import TURN_S, TURN_WEIGHT

    controller = Controller(goal=(2.0, 0.0))
    try:
        shaper, dt, a = controller.shaper, controller.settings.nmpc.dt, controller.settings.nmpc.lookahead
        shaper.model = _FlatBarrier(0.5)  # far from any obstacle: the back-up goes straight back
        axle, state, goal, subgoal = np.array([0.0, 0.0, -0.8]), np.array([0.1, 0.0, -0.8]), (2.0, 0.0), (0.3, 0.4)
        for k in range(int(3.0 / dt) + 1):
            shaper.shape(k * dt, axle, state, object(), goal, subgoal, 2.0, tracks=[object()])
        assert shaper.backups == 0  # a moving track near: waiting for it is right
        shaper.reset()
        t, backed = 0.0, None
        while backed is None and t < 4.0:
            reference, weight = shaper.shape(t, axle, state, object(), goal, subgoal, 2.0, tracks=[])
            backed = t if shaper.backups else None
            t += dt
        assert backed == pytest.approx(3.0, abs=1.5 * dt) and weight == 0.0
        behind = -np.array([math.cos(-0.8), math.sin(-0.8)])
        back = controller.settings.stall_backup_distance - a  # p's reference: the axle's, a ahead of it
        assert np.dot(reference[:2] - axle[:2], behind) == pytest.approx(back)  # straight back (flat)
        ended = t + 2.0  # BACKUP_MAX_S: the axle stands still, so the back-up ends on its timer
        while t < ended + dt:
            shaper.shape(t, axle, state, object(), goal, subgoal, 2.0, tracks=[])
            t += dt
        reference, weight = shaper.shape(t, axle, state, object(), goal, subgoal, 2.0, tracks=[])
        facing = math.atan2(0.4, 0.3)
        assert weight == TURN_WEIGHT and reference[2] == pytest.approx(facing)
        np.testing.assert_allclose(reference[:2], [0.3 + a * math.cos(facing), 0.4 + a * math.sin(facing)])
        reference, weight = shaper.shape(t + TURN_S, axle, state, object(), goal, subgoal, 2.0, tracks=[])
        assert weight == 0.0 and reference[2] == pytest.approx(-0.8)
    finally:
        controller.close()


def test_a_robot_swinging_in_place_backs_up_once_it_stayed_boxed_for_three_stall_times():
    """Swinging 0.2 m back and forth (a reverse and a forward plan in turn at a door post's end,
    robust doorway/000/p2) is never standing still: the back-up comes after BOXED_STALLS stall
    times within BOXED_M, not before; moving on (0.22 m/s straight) never triggers it."""
    from robot_agent.reference import BOXED_M, BOXED_STALLS

    for swing, expect in ((0.2, True), (None, False)):
        controller = Controller(goal=(5.0, 0.0))
        try:
            shaper, dt = controller.shaper, controller.settings.nmpc.dt
            shaper.model = _FlatBarrier(0.3)
            stall = controller.settings.stall_backup_s
            assert swing is None or swing < BOXED_M
            backed, t = None, 0.0
            while backed is None and t < BOXED_STALLS * stall + 2.0:
                x = swing * abs(math.sin(t * math.pi / 2.0)) if swing else 0.22 * t  # a 2-s swing
                axle = np.array([x, 0.0, 0.0])
                shaper.shape(t, axle, axle + [0.05, 0.0, 0.0], object(), (5.0, 0.0), None, 5.0 - x, tracks=[])
                backed = t if shaper.backups else None
                t += dt
            if expect:
                assert backed == pytest.approx(BOXED_STALLS * stall, abs=1.5 * dt)
            else:
                assert backed is None
        finally:
            controller.close()
