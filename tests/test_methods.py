"""The evaluation's methods (robot_agent.methods): each is built by name, is a ControllerProtocol and
answers with finite, bounded, reproducible commands; the scan barrier is the same function in
CasADi and numpy and its condition holds along the plan; the DWA never picks a rollout into a
LiDAR return; the agent and the launcher take --method."""

from __future__ import annotations

import dataclasses
import inspect
import math
import subprocess

import casadi
import numpy as np
import pytest
import torch
from conftest import REPO, SCENARIOS
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from scans import ray_angles, scan_of, wall_ranges

from evaluation.episode import run_episode
from nmpc_lbf.processes import nmpc_lbf_command
from robot_agent import agent_cli, node
from robot_agent.controller_protocol import ControllerProtocol
from robot_agent.dwa import DwaSettings, choose, unicycle_arcs
from robot_agent.dwa_controller import DwaController
from robot_agent.methods import DEFAULT_METHOD, METHODS, build_controller, method_settings
from robot_agent.nmpc import Nmpc
from robot_agent.nmpc_model import NmpcSettings, barrier_condition_values, lookahead_state, rollout
from robot_agent.observation import Pose
from robot_agent.scan_barrier import PAD, ScanBarrier, ScanBarrierSettings, scan_returns
from robot_agent.settings import ControllerSettings
from robot_agent.settings_error import SettingsError
from world_server.scenario import load_scenario

torch.set_num_threads(1)

RAYS = 360
ANGLES = ray_angles(RAYS)
LEARNED = ("nmpc_lbf", "paper")  # the methods with a barrier network (a start-up hold, a snapshot)


# ---- names and settings ------------------------------------------------------------------------


def test_methods_are_named_and_the_default_is_the_defaults():
    assert METHODS == ("nmpc_lbf", "paper", "scan_cbf", "dwa", "no_barrier") and DEFAULT_METHOD == "nmpc_lbf"
    assert method_settings("nmpc_lbf") == ControllerSettings()
    assert method_settings("dwa").dwa == DwaSettings()


def test_paper_settings_are_the_papers_and_keep_the_rest():
    paper, default = method_settings("paper"), ControllerSettings()
    assert paper.sampling.labeling == "paper" and paper.barrier.batching == "full"
    assert paper.train_before_solve and paper.detour_angle == 0.0 and paper.nmpc.side_bias == 0.0
    assert paper.nmpc.track_slots == 0 and paper.local_planner.planner == "none"
    # everything else is the defaults (which are the paper's Np, Ts, Q, R, gamma, delta, S, network)
    assert paper.nmpc.slack_tolerance >= 1e9
    projects = dict(
        side_bias=default.nmpc.side_bias,
        track_slots=default.nmpc.track_slots,
        slack_tolerance=default.nmpc.slack_tolerance,
        solver=default.nmpc.solver,
    )
    assert paper.nmpc.solver == "ipopt" != default.nmpc.solver  # the NLP solved to convergence
    assert dataclasses.replace(paper.nmpc, **projects) == default.nmpc
    assert paper.goal_gain_radius == default.goal_gain_radius and paper.barrier.epochs == 20
    assert paper.goal_align_weight == 0.0 < default.goal_align_weight  # the paper's fixed Q
    assert default.hold_escape and not paper.hold_escape  # the paper's robot stands still in a hold
    assert not method_settings("no_barrier").hold_escape  # the floor, as without the safety monitor


def test_each_method_has_its_barrier_and_takes_overrides_on_top():
    assert method_settings("scan_cbf").barrier_source == "scan"
    no_barrier = method_settings("no_barrier")
    assert no_barrier.barrier_source == "none" and not no_barrier.nmpc.barrier_condition
    assert no_barrier.detour_angle == 0.0
    tuned = method_settings("paper", {"horizon": 15, "gamma": "0.2"})
    assert tuned.nmpc.horizon == 15 and tuned.nmpc.gamma == 0.2 and tuned.sampling.labeling == "paper"
    assert method_settings("dwa", {"dwa_sim_time": 2.0}).dwa.dwa_sim_time == 2.0


def test_unknown_method_or_setting_is_an_error_that_names_it():
    with pytest.raises(SettingsError) as error:
        method_settings("bogus")
    assert "bogus" in str(error.value) and all(name in str(error.value) for name in METHODS)
    with pytest.raises(SettingsError, match="bogus"):
        build_controller("bogus")
    with pytest.raises(SettingsError, match="horizn"):
        method_settings("dwa", {"horizn": 3})
    with pytest.raises(SettingsError, match="barrier_condition"):
        method_settings("no_barrier", {"barrier_condition": True})


# ---- every method through ControllerProtocol -------------------------------------------------------


def drive_exact_unicycle_past_wall_and_post(controller, steps: int, ranges: np.ndarray) -> list:
    """Feed a fixed obstacle field seen from a robot that moves with its own commands (exact
    unicycle); the scan is ray-cast against a wall at x = 0.9 and a post at (0.5, 0.35)."""
    x, y, th = 0.0, 0.0, 0.0
    results = []
    for k in range(steps):
        t = 0.05 * k
        angles = ANGLES + th
        with np.errstate(divide="ignore", invalid="ignore"):
            wall = np.where(np.cos(angles) > 1e-6, (0.9 - x) / np.cos(angles), np.inf)
        oc = np.array([x - 0.5, y - 0.35])
        b = np.cos(angles) * oc[0] + np.sin(angles) * oc[1]
        disc = b * b - (oc @ oc - 0.1**2)
        with np.errstate(invalid="ignore"):
            post = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        post = np.where(post > 0, post, np.inf)
        scan_ranges = np.minimum(np.minimum(wall, post), ranges)
        scan_ranges = np.where(scan_ranges > 3.5, np.inf, scan_ranges)
        result = controller.step(scan_of(scan_ranges, t), Pose(x, y, th, t))
        controller.learn()
        results.append(result)
        v, w = result.command
        arc = unicycle_arcs(np.array([v]), np.array([w]), th, np.array([0.05]))[0, 0]
        x, y, th = x + arc[0], y + arc[1], arc[2]
    return results


@pytest.mark.parametrize("method", METHODS)
def test_every_method_answers_with_finite_bounded_reproducible_commands(method):
    steps = 6 if method == "paper" else 25  # the paper's full-batch training costs ~0.2 s a step
    runs = []
    for _ in range(2):
        controller = build_controller(method, goal=(1.2, 0.6))
        try:
            assert controller.settings.nmpc.dt == 0.05
            runs.append(drive_exact_unicycle_past_wall_and_post(controller, steps, np.full(RAYS, np.inf)))
            snapshot = controller.barrier_snapshot()
            assert (snapshot is not None) == (method in LEARNED)
        finally:
            controller.close()
    first, second = runs
    assert [r.command for r in first] == [r.command for r in second], "same inputs must give the same commands"
    for result in first:
        v, w = result.command
        assert math.isfinite(v) and math.isfinite(w) and abs(v) <= 0.22 + 1e-9 and abs(w) <= 2.84 + 1e-9
        assert result.plan.ndim == 2 and result.plan.shape[1] == 3 and np.all(np.isfinite(result.plan))
        fields = dataclasses.asdict(result.diagnostics)
        assert all(math.isfinite(value) for value in fields.values() if isinstance(value, float))
    if method in LEARNED:
        assert first[0].command == (0.0, 0.0) and first[0].diagnostics.phase == "learning"
    else:  # nothing to learn: it may move from the first scan
        assert first[0].diagnostics.phase == "navigating" and first[0].command[0] > 0.0


def _protocol_methods() -> list[str]:
    """The callables ControllerProtocol declares."""
    members = vars(ControllerProtocol).items()
    return [name for name, member in members if inspect.isfunction(member) and not name.startswith("_")]


@pytest.mark.parametrize("method", METHODS)
def test_every_methods_controller_satisfies_the_controller_protocol(method):
    """Each method's controller has every member of ControllerProtocol, and each of its methods
    takes the protocol's arguments: step's scan_pose and t by keyword, with their defaults."""
    assert {"set_goal", "step", "learn", "barrier_snapshot", "barrier_in_use", "close"} <= set(_protocol_methods())
    controller = build_controller(method, goal=(1.2, 0.6))
    try:
        assert isinstance(controller, ControllerProtocol)
        for name in _protocol_methods():
            wanted = inspect.signature(getattr(ControllerProtocol, name)).parameters
            offered = inspect.signature(getattr(controller, name)).parameters
            assert list(offered) == [p for p in wanted if p != "self"], f"{method}: {name}{tuple(offered)}"
        step = inspect.signature(controller.step).parameters
        for keyword in ("scan_pose", "t"):
            assert step[keyword].kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
            assert step[keyword].default is None
        result = controller.step(scan_of(np.full(RAYS, np.inf), 0.0), Pose(0.0, 0.0, 0.0, 0.0), scan_pose=None, t=0.0)
        assert math.isfinite(result.command[0]) and math.isfinite(result.command[1])
        in_use = controller.barrier_in_use(scan_of(np.full(RAYS, 2.0), 0.0), Pose(0.0, 0.0, 0.0, 0.0))
        assert (in_use is None) == (method in ("dwa", "no_barrier"))
    finally:
        controller.close()


# ---- scan_cbf's barrier ------------------------------------------------------------------------------


def test_scan_barrier_in_casadi_equals_its_numpy_evaluation():
    barrier = ScanBarrier(ScanBarrierSettings(), delta=0.2)
    rng = np.random.default_rng(4)
    returns = np.full((barrier.n_returns, 2), PAD)
    returns[:40] = rng.uniform(-1.5, 1.5, (40, 2))  # 40 real returns, the rest padding
    params = np.concatenate([returns[:, 0], returns[:, 1]])
    points = np.vstack([rng.uniform(-2, 2, (20, 2)), returns[:3] + 1e-3])  # some right at a return
    p = casadi.MX.sym("p", 2, len(points))
    w = casadi.MX.sym("w", barrier.n_params)
    function = casadi.Function("h", [p, w], [barrier.casadi_batch(p, w)])
    np.testing.assert_allclose(
        np.asarray(function(points.T, params)).ravel(), barrier.evaluate(params, points), atol=1e-12
    )
    jacobian = casadi.Function("j", [p, w], [casadi.jacobian(barrier.casadi_batch(p, w), p)])
    assert np.all(np.isfinite(np.asarray(jacobian(points.T, params))))


def test_scan_barrier_is_positive_far_from_returns_negative_near_them_and_never_optimistic():
    settings = ScanBarrierSettings()
    barrier = ScanBarrier(settings, delta=0.2)
    pose = Pose(0.3, -0.2, 0.4)
    scan = scan_of(wall_ranges(0.6, ANGLES))  # a wall 0.6 m ahead along the heading 0.4
    params = barrier.parameters(scan, pose)
    heading = np.array([math.cos(0.4), math.sin(0.4)])
    origin = np.array([pose.x, pose.y])
    assert barrier.evaluate(params, origin[None])[0] > 0.3  # 0.6 m from the wall
    near = origin + np.outer([0.45, 0.5, 0.6, 0.7], heading)  # within delta of the wall, and behind it
    assert np.all(barrier.evaluate(params, near) < 0)
    # the smooth minimum never reads more than the distance to the nearest return (of all of them)
    returns, _ = scan_returns(scan, pose)
    points = origin + np.random.default_rng(1).uniform(-0.4, 0.4, (300, 2))
    true = np.min(np.hypot(*(points[:, None, :] - returns[None, :, :]).transpose(2, 0, 1)), axis=1)
    h = barrier.evaluate(params, points)
    assert np.all(h <= np.minimum(true, settings.scan_cap) - 0.2 + 5e-3)
    # free space: the cap, everywhere
    free = barrier.parameters(scan_of(np.full(RAYS, np.inf)), pose)
    np.testing.assert_allclose(barrier.evaluate(free, points), settings.scan_cap - 0.2, atol=1e-12)


def test_scan_barrier_keeps_the_nearest_thinned_returns_in_a_fixed_count():
    settings = ScanBarrierSettings(scan_max_returns=16, scan_spacing=0.05)
    barrier = ScanBarrier(settings, delta=0.2)
    ranges = np.where(np.arange(RAYS) % 2 == 0, 0.4, 1.2)  # a near ring and a far one, interleaved
    ranges[:10] = np.nan  # invalid rays are skipped
    pose = Pose(1.0, 2.0, 0.0)
    params = barrier.parameters(scan_of(ranges), pose)
    assert params.shape == (32,)
    kept = barrier.returns_of(params)
    assert len(kept) == 16
    distances = np.hypot(kept[:, 0] - pose.x, kept[:, 1] - pose.y)
    np.testing.assert_allclose(distances, 0.4, atol=1e-9)  # only the near ring: the nearest are kept
    cells = {tuple(c) for c in np.floor((kept - [pose.x, pose.y]) / 0.05).astype(int)}
    assert len(cells) == len(kept)  # at most one per cell


def test_barrier_condition_holds_along_the_scan_cbf_plan_toward_a_wall():
    nmpc_settings = NmpcSettings()
    barrier = ScanBarrier(ScanBarrierSettings(), delta=0.2)
    nmpc = Nmpc(nmpc_settings, barrier)
    assert nmpc.layer_sizes is None and nmpc.n_barrier_params == barrier.n_params
    state = lookahead_state(0.0, 0.0, 0.0, nmpc_settings.lookahead)
    behind_wall = np.array([2.0, 0.0, 0.0])
    for _ in range(8):  # warm-started steps driving at the wall, each with the scan from where it is
        params = barrier.parameters(
            scan_of(wall_ranges(0.6 - state[0] + 0.05, ANGLES)), Pose(state[0] - 0.05, state[1], 0.0)
        )
        result = nmpc.solve(state, behind_wall, params)
        assert result.success and result.fallback == ""
        h = barrier.evaluate(params, result.states[:, :2])
        assert np.all(barrier_condition_values(h, nmpc_settings.gamma) >= -result.max_slack - 1e-6)
        assert result.max_slack < 1e-2
        np.testing.assert_allclose(
            rollout(state, result.inputs, nmpc_settings.dt, nmpc_settings.lookahead), result.states, atol=1e-6
        )
        state = result.states[1]
    assert result.states[:, 0].max() < 0.6 - 0.15  # it stops short of the band in front of the wall


# ---- dwa ------------------------------------------------------------------------------------------


def test_dwa_rollouts_are_exact_unicycle_arcs():
    v, w = np.array([0.2, 0.1, 0.0]), np.array([1.0, 0.0, -0.5])
    arcs = unicycle_arcs(v, w, 0.3, np.array([1.7]))[:, -1]
    for i in range(3):
        x = y = 0.0
        th, dt = 0.3, 1e-4
        for _ in range(17000):
            x, y, th = x + v[i] * math.cos(th) * dt, y + v[i] * math.sin(th) * dt, th + w[i] * dt
        np.testing.assert_allclose(arcs[i], (x, y, th), atol=1e-4)


@hypothesis_settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    share=st.floats(0.02, 1.0),
    nearest=st.floats(0.11, 1.0),
    v0=st.floats(0.0, 0.22),
    w0=st.floats(-1.0, 1.0),
    goal_angle=st.floats(-math.pi, math.pi),
)
def test_dwa_never_picks_a_rollout_that_comes_nearer_a_return_than_it_may(seed, share, nearest, v0, w0, goal_angle):
    settings = DwaSettings()
    rng = np.random.default_rng(seed)
    ranges = np.where(rng.random(RAYS) < share, rng.uniform(nearest, nearest + 1.5, RAYS), np.inf)
    pose = (0.4, -0.3, float(rng.uniform(-math.pi, math.pi)))
    returns, _ = scan_returns(scan_of(ranges), Pose(*pose))
    goal = (pose[0] + 2 * math.cos(goal_angle), pose[1] + 2 * math.sin(goal_angle))
    choice = choose(settings, pose, (v0, w0), goal, returns, 0.05)
    if choice.fallback:
        assert choice.command == (0.0, 0.0)
        return
    v, w = choice.command
    fine = unicycle_arcs(np.array([v]), np.array([w]), pose[2], np.linspace(0, settings.dwa_sim_time, 2001))[0]
    path = fine[:, :2] + pose[:2]
    least = np.min(np.hypot(*(path[:, None, :] - returns[None, :, :]).transpose(2, 0, 1))) if len(returns) else np.inf
    now = np.min(np.hypot(*(returns - pose[:2]).T)) if len(returns) else np.inf
    keep = settings.dwa_robot_radius + settings.dwa_safety_margin
    assert least >= min(keep, now) - 1e-4  # never nearer than radius + margin, or than now if nearer
    assert least > settings.dwa_robot_radius  # the start is clear (nearest >= 0.11): never a hit


def ring_from_inside(x: float, y: float, theta: float, radius: float) -> np.ndarray:
    """Ranges to a circular wall of `radius` about the origin, seen from (x, y) inside it."""
    angles = ANGLES + theta
    b = x * np.cos(angles) + y * np.sin(angles)
    return -b + np.sqrt(b * b - (x * x + y * y - radius * radius))


def test_dwa_brakes_when_boxed_in_and_never_closes_in():
    settings = DwaSettings()
    keep = settings.dwa_robot_radius + settings.dwa_safety_margin
    controller = DwaController(goal=(3.0, 0.0))
    for k in range(4):  # up to speed in free space
        result = controller.step(scan_of(np.full(RAYS, np.inf), 0.05 * k), Pose(0.0, 0.0, 0.0, 0.05 * k))
    assert result.command[0] == pytest.approx(0.22)
    # boxed in by a ring 0.25 m around it: from 0.22 m/s no rollout in the window keeps clear
    result = controller.step(scan_of(ring_from_inside(0.0, 0.0, 0.0, 0.25), 0.2), Pose(0.0, 0.0, 0.0, 0.2))
    assert result.command == (0.0, 0.0) and result.diagnostics.fallback == "brake"
    assert result.diagnostics.fallbacks_total == 1 and result.diagnostics.solver_success
    # from rest it may creep and turn inside the ring, but never nearer than radius + margin
    x = y = th = 0.0
    for k in range(5, 80):
        result = controller.step(scan_of(ring_from_inside(x, y, th, 0.25), 0.05 * k), Pose(x, y, th, 0.05 * k))
        v, w = result.command
        arc = unicycle_arcs(np.array([v]), np.array([w]), th, np.array([0.05]))[0, 0]
        x, y, th = x + arc[0], y + arc[1], arc[2]
        assert 0.25 - math.hypot(x, y) >= keep - 1e-4
    assert abs(result.command[0]) < 0.02  # it ends up (nearly) standing: there is nowhere to go
    too_near = DwaController(goal=(3.0, 0.0)).step(scan_of(np.full(RAYS, 0.11)), Pose(0.0, 0.0, 0.0))
    assert too_near.command[0] == 0.0  # nearer than radius + margin already: it may only turn


FREE = """
[world]
name = "free"
bounds = [-2.0, -2.0, 2.0, 2.0]
dt = 0.05
duration = 30.0
seed = 0
mode = "lockstep"

[[robots]]
name = "tb3_1"
start = [-1.2, -0.6, 0.0]
goal = [1.0, 0.8]
"""


def test_dwa_reaches_a_goal_in_free_space(tmp_path):
    path = tmp_path / "free.toml"
    path.write_text(FREE)
    outcome = run_episode(load_scenario(path), "dwa", until=20.0)
    robot = outcome.tracks["tb3_1"]
    assert robot.reached and not robot.collided and robot.final_error() <= 0.1, outcome.table()
    assert robot.started_moving_s == 0.0


@pytest.mark.parametrize("method", ["scan_cbf", "dwa"])
def test_short_closed_loop_in_the_papers_scenario_has_no_collision(method):
    outcome = run_episode(load_scenario(SCENARIOS / "scenario1_static.toml"), method, until=12.0)
    robot = outcome.tracks["tb3_1"]
    assert not robot.collided and robot.min_clearance_obstacle > 0.0, outcome.table()
    assert robot.final_error() < 2.83 - 1.0, outcome.table()  # it made progress (started 2.83 m away)
    assert robot.fallbacks == 0 and robot.started_moving_s == 0.0


# ---- the agent and the launcher take --method ---------------------------------------------------------


def test_agent_with_an_unknown_method_exits_2_naming_the_methods():
    done = subprocess.run(
        nmpc_lbf_command("agent", "--robot", "tb3_1", "--method", "bogus"), capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2
    assert "--method" in done.stderr and "bogus" in done.stderr and all(m in done.stderr for m in METHODS)


def test_launcher_passes_the_method_to_every_agent():
    from nmpc_lbf_deploy.launch import LaunchError, parse_args, plan_run

    scenario = REPO / "tests" / "data" / "two_robots.toml"
    plan = plan_run(scenario, None, "dwa")
    for flags in plan.agent_args.values():
        assert agent_cli.build_parser().parse_args(flags).method == "dwa"
    assert agent_cli.build_parser().parse_args(plan_run(scenario, None).agent_args["tb3_1"]).method == DEFAULT_METHOD
    assert parse_args([str(scenario), "--out", "x", "--method", "scan_cbf"]).method == "scan_cbf"
    with pytest.raises(LaunchError, match="bogus"):
        plan_run(scenario, None, "bogus")


class FakePublisher:
    def __init__(self, key: str, sent: dict):
        self.key, self.sent = key, sent

    def put(self, payload) -> None:
        self.sent.setdefault(self.key, []).append(payload)


class FakeSession:
    """Just enough of a Zenoh session for AgentNode's publishers and subscribers."""

    def __init__(self):
        self.sent: dict[str, list] = {}

    def declare_publisher(self, key, **_):
        return FakePublisher(key, self.sent)

    def declare_subscriber(self, key, callback):
        return None


@pytest.mark.parametrize("method, publishes_barrier", [("dwa", False), ("nmpc_lbf", True)])
def test_node_publishes_the_barrier_only_for_a_learned_one(method, publishes_barrier):
    session = FakeSession()
    controller = build_controller(method, goal=(1.0, 0.0))
    try:
        agent = node.AgentNode(session, controller, node.NodeSettings(robot="tb3_1"))
        agent.control_step(50_000_000, scan_of(np.full(RAYS, 2.0), 0.05), Pose(0.0, 0.0, 0.0, 0.05))
    finally:
        controller.close()
    keys = agent.keys
    assert len(session.sent[keys.cmd_vel]) == 1 and len(session.sent[keys.diagnostics]) == 1
    assert (keys.barrier in session.sent) == publishes_barrier
