"""The NMPC-LBF problem: batched barrier equals the exported one, the barrier condition holds along
the plan for the barrier used, and failures never reach the robot."""

from __future__ import annotations

import dataclasses
import math

import casadi
import numpy as np
import pytest
import torch
from scans import ray_angles, scan_of, wall_ranges

from robot_agent import barrier_export
from robot_agent.barrier import BarrierLearner, BarrierSettings
from robot_agent.nmpc import FALLBACK_BRAKE, FALLBACK_SHIFTED, FALLBACK_SLACK, Nmpc
from robot_agent.nmpc_model import (
    NmpcSettings,
    barrier_condition_values,
    batched_barrier,
    inactive_tracks,
    lookahead_state,
    rollout,
    track_distances,
)
from robot_agent.observation import Pose
from robot_agent.sampling import SamplingSettings, sample_scan

SIZES = barrier_export.PAPER_LAYER_SIZES


def learned_wall_barrier(distance: float) -> np.ndarray:
    """Barrier parameters learned (until trusted) from a wall `distance` m ahead of the robot.

    By the paper's Adam on its 50 samples on every ray: the solves below were tuned on that barrier (the
    learner is not what these tests test)."""
    torch.set_num_threads(1)
    learner = BarrierLearner(BarrierSettings(optimizer="adam"))
    scan = scan_of(wall_ranges(distance, ray_angles()), dtype=np.float32)
    samples = sample_scan(scan, Pose(0.0, 0.0, 0.0), SamplingSettings(samples_per_ray=50, ray_stride=1))
    for _ in range(200):
        learner.update(samples, 0.0)
        if learner.trusted:
            break
    assert learner.trusted, "the learner never trusted a plain wall"
    return barrier_export.barrier_parameters(learner.snapshot())


@pytest.fixture(scope="module")
def wall_barrier() -> np.ndarray:
    """A wall 0.6 m ahead of the robot."""
    return learned_wall_barrier(0.6)


def test_batched_barrier_equals_exported_function():
    rng = np.random.default_rng(3)
    params = np.concatenate([rng.normal(0, 0.5, barrier_export.n_weights(SIZES)), [0.3, -0.2], [0.7]])
    points = rng.uniform(-2, 2, (7, 2))
    p = casadi.MX.sym("p", 2, 7)
    w = casadi.MX.sym("w", params.size)
    batched = casadi.Function("b", [p, w], [batched_barrier(SIZES, p, w)])
    expected = barrier_export.evaluate_parameters(SIZES, params, points)
    np.testing.assert_allclose(np.asarray(batched(points.T, params)).ravel(), expected, atol=1e-12)


@pytest.mark.parametrize("solver", ["rti", "ipopt"])
def test_barrier_condition_holds_along_plan_toward_a_wall(wall_barrier, solver):
    settings = NmpcSettings(solver=solver)
    nmpc = Nmpc(settings, SIZES)
    state = lookahead_state(0.0, 0.0, 0.0, settings.lookahead)
    goal_behind_wall = np.array([2.0, 0.0, 0.0])
    for _ in range(5):  # a few warm-started steps driving at the wall
        result = nmpc.solve(state, goal_behind_wall, wall_barrier)
        assert result.success and result.fallback == ""
        h = barrier_export.evaluate_parameters(SIZES, wall_barrier, result.states[:, :2])
        condition = barrier_condition_values(h, settings.gamma)
        assert np.all(condition >= -max(result.max_slack, 0.0) - 1e-6)
        assert result.max_slack < 1e-2
        # the plan is a trajectory of the model with the planned inputs
        np.testing.assert_allclose(
            rollout(state, result.inputs, settings.dt, settings.lookahead), result.states, atol=1e-6
        )
        state = result.states[1]
    # ... so the plan stops short of the unsafe band in front of the wall
    assert result.states[:, 0].max() < 0.6 - 0.1


def test_without_condition_the_plan_goes_through_the_wall(wall_barrier):
    settings = NmpcSettings(barrier_condition=False)
    nmpc = Nmpc(settings, SIZES)
    state = lookahead_state(0.0, 0.0, 0.0, settings.lookahead)
    for _ in range(60):
        result = nmpc.solve(state, np.array([2.0, 0.0, 0.0]), None)
        state = result.states[1]
    assert state[0] > 0.6


def replace_solver(nmpc: Nmpc, solver) -> None:
    """Every problem of the NMPC (with and without tracks) solved by `solver` instead."""
    nmpc._problems = {k: dataclasses.replace(p, solver=solver) for k, p in nmpc._problems.items()}
    nmpc._problem = nmpc._problems[nmpc._problem.n_tracks]


def test_failed_solve_falls_back_to_shifted_plan_then_brakes(wall_barrier):
    settings = NmpcSettings(solver="ipopt")
    nmpc = Nmpc(settings, SIZES)
    state = lookahead_state(0.0, 0.0, 0.0, settings.lookahead)
    good = nmpc.solve(state, np.array([2.0, 0.0, 0.0]), wall_barrier)
    assert good.success

    def broken_solver(**_):
        raise RuntimeError("simulated solver crash")

    replace_solver(nmpc, broken_solver)
    shifted = nmpc.solve(good.states[1], np.array([2.0, 0.0, 0.0]), wall_barrier)
    assert shifted.fallback == FALLBACK_SHIFTED and not shifted.success
    np.testing.assert_allclose(shifted.command, good.inputs[1], atol=1e-9)
    assert nmpc.fallbacks == 1 and nmpc.solver_failures == 1

    # a barrier that calls everything unsafe: the shifted plan no longer satisfies the condition
    unsafe = wall_barrier.copy()
    unsafe[barrier_export.n_weights(SIZES) - 1] -= 100.0  # output bias
    braked = nmpc.solve(shifted.states[1], np.array([2.0, 0.0, 0.0]), unsafe)
    assert braked.fallback == FALLBACK_BRAKE and braked.command == (0.0, 0.0)
    assert nmpc.fallbacks == 2


def test_unusable_iterate_is_rejected(wall_barrier):
    nmpc = Nmpc(NmpcSettings(solver="ipopt"), SIZES)
    real = nmpc._problem.solver

    class HugeIterate:
        def __call__(self, **kwargs):
            out = real(**kwargs)
            return {**out, "x": out["x"] * 0 + 1e9}

        def stats(self):
            return {"success": True, "return_status": "Solve_Succeeded", "iter_count": 3}

    replace_solver(nmpc, HugeIterate())
    result = nmpc.solve(lookahead_state(0, 0, 0, 0.05), np.array([2.0, 0.0, 0.0]), wall_barrier)
    assert result.fallback == FALLBACK_BRAKE and all(map(math.isfinite, result.command))
    assert np.all(np.isfinite(result.states))


def test_non_finite_inputs_are_rejected_clearly(wall_barrier):
    nmpc = Nmpc(NmpcSettings(), SIZES)
    with pytest.raises(ValueError, match="finite"):
        nmpc.solve(np.array([np.nan, 0, 0]), np.zeros(3), wall_barrier)
    with pytest.raises(ValueError, match="barrier_params"):
        nmpc.solve(np.zeros(3), np.ones(3), np.full_like(wall_barrier, np.inf))
    with pytest.raises(ValueError, match="required"):
        nmpc.solve(np.zeros(3), np.ones(3), None)


@pytest.fixture(scope="module")
def open_barrier() -> np.ndarray:
    """A wall 3 m ahead: free space around the robot."""
    return learned_wall_barrier(3.0)


def test_track_distances_follow_the_constant_velocity_prediction():
    tracks = np.array([[1.0, 0.0, -0.5, 0.0, 0.3], *inactive_tracks(np.zeros(3), 1)])
    points = np.array([[0.0, 0.0], [0.0, 0.0]])
    g = track_distances(points, np.array([0.0, 1.0]), tracks)
    np.testing.assert_allclose(g[0], [1.0 - 0.3, 0.5 - 0.3])
    assert np.all(g[1] > 900)  # an unused slot never constrains


def test_an_oncoming_tracked_obstacle_is_kept_clear_along_its_predicted_path(open_barrier):
    """A disc (R = 0.4 with delta) comes head-on at 0.15 m/s: the learned barrier sees only free space,
    the track condition holds along every plan, and the closed loop never enters the moving disc."""
    settings = NmpcSettings()
    nmpc = Nmpc(settings, SIZES)
    state = lookahead_state(0.0, 0.0, 0.0, settings.lookahead)
    obstacle = np.array([1.2, 0.02, -0.15, 0.0, 0.4])
    closest = math.inf
    for _ in range(60):
        result = nmpc.solve(state, np.array([2.5, 0.0, 0.0]), open_barrier, tracks=obstacle[None, :])
        assert result.success
        g = track_distances(result.states[:, :2], np.arange(settings.horizon + 1) * settings.dt, obstacle[None, :])[0]
        assert np.all(barrier_condition_values(g, settings.track_gamma) >= -result.max_slack - 1e-6)
        state = result.states[1]
        obstacle[:2] += settings.dt * obstacle[2:4]
        closest = min(closest, math.dist(state[:2], obstacle[:2]) - obstacle[4])
    assert closest > -1e-3
    without = Nmpc(NmpcSettings(track_slots=0), SIZES)
    state, obstacle = lookahead_state(0.0, 0.0, 0.0, settings.lookahead), np.array([1.2, 0.02, -0.15, 0.0, 0.4])
    closest = math.inf
    for _ in range(60):
        state = without.solve(state, np.array([2.5, 0.0, 0.0]), open_barrier).states[1]
        obstacle[:2] += settings.dt * obstacle[2:4]
        closest = min(closest, math.dist(state[:2], obstacle[:2]) - obstacle[4])
    assert closest < -0.2  # without the track the robot drives into it


def test_a_far_track_changes_nothing_and_switching_problems_keeps_solving(open_barrier):
    """With a track far away the plan equals the one without tracks (the unused-slot problem and the
    plain one are the same optimum); switching between them warm-starts the primal and succeeds."""
    settings = NmpcSettings()
    nmpc, plain = Nmpc(settings, SIZES), Nmpc(settings, SIZES)
    state, goal = lookahead_state(0.0, 0.0, 0.0, settings.lookahead), np.array([2.0, 0.5, 0.0])
    far = np.array([[-20.0, 0.0, 0.1, 0.0, 0.4]])
    for k in range(6):
        with_track = nmpc.solve(state, goal, open_barrier, tracks=far if k % 2 else None)
        without = plain.solve(state, goal, open_barrier)
        assert with_track.success and without.success
        np.testing.assert_allclose(with_track.states, without.states, atol=2e-3)
        state = without.states[1]


def test_a_solve_that_needs_slack_brakes_unless_the_tolerance_is_the_papers(wall_barrier):
    """Inside the band (a barrier that calls everything unsafe) the condition holds only with slack:
    the robot brakes (slack_brake, warm start kept, counted as a fallback); the paper's soft condition
    (slack_tolerance 1e9) drives on."""
    unsafe = wall_barrier.copy()
    unsafe[barrier_export.n_weights(SIZES) - 1] -= 0.5  # output bias: h below -0.2 everywhere near
    state, goal = lookahead_state(0.0, 0.0, 0.0, 0.05), np.array([0.5, 0.0, 0.0])
    nmpc = Nmpc(NmpcSettings(), SIZES)
    braked = nmpc.solve(state, goal, unsafe)
    assert braked.fallback == FALLBACK_SLACK and braked.command == (0.0, 0.0) and braked.max_slack > 1e-3
    assert nmpc.fallbacks == 1 and nmpc.solver_failures == 0 and nmpc._prev_inputs is not None
    soft = Nmpc(NmpcSettings(slack_tolerance=1e9), SIZES).solve(state, goal, unsafe)
    assert soft.fallback == "" and soft.success and abs(soft.command[0]) > 0.01  # backs away from the wall


def test_no_slack_brake_where_standing_still_is_hit_by_a_tracked_obstacle(wall_barrier):
    """Inside the band with a disc coming at the robot: braking would leave it in the disc's way,
    so the solve's plan (with slack) is applied and the robot moves; without the disc it brakes."""
    unsafe = wall_barrier.copy()
    unsafe[barrier_export.n_weights(SIZES) - 1] -= 0.5
    state, goal = lookahead_state(0.0, 0.0, 0.0, 0.05), np.array([0.5, 0.0, 0.0])
    oncoming = np.array([[0.45, 0.0, -0.3, 0.0, 0.3]])  # reaches the standing robot in about 0.5 s
    assert Nmpc(NmpcSettings(), SIZES).solve(state, goal, unsafe).fallback == FALLBACK_SLACK
    evading = Nmpc(NmpcSettings(), SIZES).solve(state, goal, unsafe, tracks=oncoming)
    assert evading.fallback == "" and evading.success and abs(evading.command[0]) > 0.01


def test_a_failed_solve_in_a_discs_path_evades_without_entering_the_wall_or_the_disc(wall_barrier):
    """A failed solve with a disc coming from behind: braking would be hit, so the robot evades
    (fallback "evade") with a constant command that keeps h >= 0 (the wall 0.6 m ahead) and the
    disc's predicted path clear; with nothing coming it brakes."""
    state = lookahead_state(0.0, 0.0, 0.0, 0.05)
    behind = np.array([[-0.5, 0.0, 0.3, 0.0, 0.35]])  # reaches the standing robot in about 0.7 s
    nmpc = Nmpc(NmpcSettings(), SIZES)
    assert nmpc._fall_back(state, wall_barrier, "test", 0, 0.0, None).fallback == "brake"
    result = nmpc._fall_back(state, wall_barrier, "test", 0, 0.0, behind)
    assert result.fallback == "evade" and result.command != (0.0, 0.0)
    assert nmpc.barrier_along(result.states, wall_barrier).min() >= 0.0
    times = np.arange(len(result.states)) * nmpc.settings.dt
    assert track_distances(result.states[:, :2], times, behind).min() >= 0.0
