"""solver = "rti": the condensed sensitivities are the rollout's derivatives, repeated steps reach
IPOPT's optimum in the open, and toward a wall the plan keeps the learned barrier's condition."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_nmpc import SIZES, learned_wall_barrier

from robot_agent import barrier_export
from robot_agent import nmpc as nmpc_module
from robot_agent.nmpc import Nmpc
from robot_agent.nmpc_model import NetworkBarrier, NmpcSettings, barrier_condition_values, lookahead_state, rollout
from robot_agent.rti import RtiSolver

RTI = NmpcSettings(solver="rti")  # the default, named: these tests are about it


@pytest.fixture(autouse=True)
def rti_alone(monkeypatch):
    """rti's own plans: no step handed to IPOPT, unless a test sets RTI_STALL_PROGRESS again."""
    monkeypatch.setattr(nmpc_module, "RTI_STALL_PROGRESS", 0.0)


@pytest.fixture(scope="module")
def wall_barrier() -> np.ndarray:
    return learned_wall_barrier(0.6)


def test_the_sensitivities_are_the_rollouts_derivatives():
    rng = np.random.default_rng(5)
    solver = RtiSolver(RTI, NetworkBarrier(SIZES))
    state = np.array([0.3, -0.2, 0.7])
    inputs = np.column_stack([rng.uniform(-0.2, 0.2, RTI.horizon), rng.uniform(-2.0, 2.0, RTI.horizon)])
    g = solver._sensitivities(rollout(state, inputs, RTI.dt, RTI.lookahead), inputs)
    e = 1e-6
    for j in range(2 * RTI.horizon):
        bumped = inputs.copy().ravel()
        bumped[j] += e
        plus = rollout(state, bumped.reshape(-1, 2), RTI.dt, RTI.lookahead)
        bumped[j] -= 2 * e
        minus = rollout(state, bumped.reshape(-1, 2), RTI.dt, RTI.lookahead)
        np.testing.assert_allclose(g[:, :, j], (plus - minus) / (2 * e), atol=1e-7)


def test_repeated_steps_from_one_state_reach_ipopts_optimum_in_the_open(wall_barrier):
    """Far from the wall (h large, the side bias off) the real-time iteration's fixed point is the
    NLP's solution: solving again and again from the same state converges to IPOPT's plan."""
    ipopt, rti = Nmpc(NmpcSettings(solver="ipopt"), SIZES), Nmpc(dataclasses.replace(RTI, rti_iterations=1), SIZES)
    state = lookahead_state(-1.0, 0.0, 0.3, RTI.lookahead)
    reference = np.array([-0.5, 0.2, 0.0])
    exact = ipopt.solve(state, reference, wall_barrier)
    assert exact.success
    for _ in range(15):
        result = rti.solve(state, reference, wall_barrier)
        assert result.success and result.fallback == ""
    np.testing.assert_allclose(result.inputs, exact.inputs, atol=2e-3)


def test_toward_a_wall_every_plan_keeps_the_barrier_condition(wall_barrier):
    """Driving at the wall behind which the goal is: each applied plan keeps the learned barrier's
    condition (as IPOPT's does), and the robot stops short of the wall."""
    nmpc = Nmpc(RTI, SIZES)
    state = lookahead_state(0.0, 0.0, 0.0, RTI.lookahead)
    goal_behind_wall = np.array([2.0, 0.0, 0.0])
    for _ in range(60):
        result = nmpc.solve(state, goal_behind_wall, wall_barrier)
        assert result.success and result.fallback == ""
        h = barrier_export.evaluate_parameters(SIZES, wall_barrier, result.states[:, :2])
        assert np.all(barrier_condition_values(h, RTI.gamma) >= -1e-6)
        state = result.states[1]
    h_now = barrier_export.evaluate_parameters(SIZES, wall_barrier, state[None, :2])[0]
    assert h_now >= -1e-3 and state[0] < 0.6


def test_a_stalled_rti_plan_is_solved_by_ipopt_instead(wall_barrier, monkeypatch):
    """Stopped short of the wall that the goal is behind, rti's plan makes no progress: with
    RTI_STALL_PROGRESS the step is IPOPT's, the same plan as solver ipopt's from the same warm
    start; without it the plan stays rti's own, and no step is handed over."""
    alone = Nmpc(RTI, SIZES)
    state = lookahead_state(0.0, 0.0, 0.0, RTI.lookahead)
    goal_behind_wall = np.array([2.0, 0.0, 0.0])
    for _ in range(60):
        own = alone.solve(state, goal_behind_wall, wall_barrier)
        state = own.states[1]
    assert alone.rti_handovers == 0 and not own.status.startswith("ipopt")
    assert np.hypot(*(own.states[-1, :2] - own.states[0, :2])) < 0.02  # stalled at the wall
    monkeypatch.setattr(nmpc_module, "RTI_STALL_PROGRESS", 0.02)
    ipopt, handing = Nmpc(NmpcSettings(solver="ipopt"), SIZES), Nmpc(RTI, SIZES)
    for nmpc in (ipopt, handing):
        nmpc._prev_inputs = alone._prev_inputs  # the same warm start
    exact, handed = (nmpc.solve(state, goal_behind_wall, wall_barrier) for nmpc in (ipopt, handing))
    assert handing.rti_handovers == 1 and handed.status.startswith("ipopt after rti")
    np.testing.assert_allclose(handed.inputs, exact.inputs, atol=1e-9)
    # IPOPT stalls at the wall too: a futile handover, so the next steps keep rti's plans a while
    monkeypatch.setattr(nmpc_module, "RTI_HANDOVER_PAUSE_STEPS", 5)
    handing._handover_pause = 0
    statuses = []
    for _ in range(12):
        result = handing.solve(state, goal_behind_wall, wall_barrier)
        statuses.append(result.status.startswith("ipopt after rti"))
        state = result.states[1]
    assert statuses == [True] + [False] * 5 + [True] + [False] * 5
    assert handing.rti_handovers == 3


def test_a_handover_that_helps_does_not_pause_the_next(wall_barrier, monkeypatch):
    """rti made to stand still in the open: IPOPT's plan makes progress every time, so every step is
    handed over; the pause is only for handovers that IPOPT could not improve on."""
    monkeypatch.setattr(nmpc_module, "RTI_STALL_PROGRESS", 0.02)
    nmpc = Nmpc(RTI, SIZES)
    real = nmpc._rti.solve

    def standing(*args):
        plan = real(*args)
        still = np.repeat(plan.states[:1], len(plan.states), axis=0)
        return dataclasses.replace(plan, inputs=np.zeros_like(plan.inputs), states=still)

    monkeypatch.setattr(nmpc._rti, "solve", standing)
    state = lookahead_state(-1.0, 0.0, 0.0, RTI.lookahead)
    for _ in range(5):
        result = nmpc.solve(state, np.array([0.0, 0.0, 0.0]), wall_barrier)
        assert result.status.startswith("ipopt after rti") and result.fallback == ""
        state = result.states[1]
    assert nmpc.rti_handovers == 5 and state[0] > -1.0 + 0.04


def test_rti_refuses_state_bounds():
    with pytest.raises(ValueError, match="state_bounds"):
        NmpcSettings(solver="rti", state_bounds=(-1.0, -1.0, 1.0, 1.0))


def test_a_closed_loop_in_the_papers_scenario_with_rti_reaches_the_goal_without_collision():
    from conftest import SCENARIOS

    from evaluation.episode import run_episode
    from world_server.scenario import load_scenario

    outcome = run_episode(load_scenario(SCENARIOS / "scenario1_static.toml"), "nmpc_lbf", overrides={"solver": "rti"})
    robot = outcome.tracks["tb3_1"]
    assert robot.reached and not robot.collided and robot.min_clearance_obstacle > 0.0, outcome.table()
