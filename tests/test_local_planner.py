"""The local planner's grid (ray marking, decay, inflation), its search (finds the door, no path when
boxed in) and its subgoal (the goal in the open, hysteresis between two sides), on synthetic scans."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st

from robot_agent.local_planner import LocalPlanner, LocalPlannerSettings, OccupancyGrid, search
from robot_agent.observation import Pose, Scan

RANGE_MAX = 3.5


def cast(pose: Pose, segments, circles=(), rays: int = 360, stamp: float = 0.0) -> Scan:
    """A 360-ray scan at pose of line segments [(x0, y0, x1, y1)] and circles [(x, y, r)]: the
    nearest intersection along each ray, +inf without one within RANGE_MAX."""
    angles = -math.pi + 2 * math.pi * np.arange(rays) / rays
    d = np.stack([np.cos(angles + pose.theta), np.sin(angles + pose.theta)], axis=1)
    o = np.array([pose.x, pose.y])
    best = np.full(rays, np.inf)
    for x0, y0, x1, y1 in segments:
        p, e = np.array([x0, y0]), np.array([x1 - x0, y1 - y0])
        denom = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            w = p - o
            t = (w[0] * (-e[1]) - w[1] * (-e[0])) / denom
            s = (d[:, 0] * w[1] - d[:, 1] * w[0]) / denom
        ok = (np.abs(denom) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
        best = np.where(ok & (t < best), t, best)
    for cx, cy, r in circles:
        w = o - np.array([cx, cy])
        b = d @ w
        disc = b * b - (w @ w - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        ok = (disc >= 0) & (t > 0)
        best = np.where(ok & (t < best), t, best)
    best[best > RANGE_MAX] = np.inf
    return Scan(best, -math.pi, 2 * math.pi / rays, 0.12, RANGE_MAX, stamp)


def box(x0, y0, x1, y1):
    return [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


def cell_value(grid: OccupancyGrid, array: np.ndarray, x: float, y: float):
    i, j = grid.cell_of(np.array([[x, y]]))[0]
    return array[i, j]


def integrate(planner_or_grid, pose: Pose, segments, circles=(), times: int = 4, t0: float = 0.0, dt: float = 0.2):
    grid = getattr(planner_or_grid, "grid", planner_or_grid)
    for k in range(times):
        grid.integrate(cast(pose, segments, circles, stamp=t0 + k * dt), pose)


WALL = [(1.0, -1.0, 1.0, 1.0)]


def test_rays_mark_their_return_occupied_the_way_there_free_and_nothing_behind():
    grid = OccupancyGrid()
    integrate(grid, Pose(0.0, 0.0, 0.3), WALL)
    occupied = grid.occupied()
    assert cell_value(grid, occupied, 1.02, 0.0) and cell_value(grid, occupied, 1.02, 0.7)
    assert cell_value(grid, grid.evidence, 0.5, 0.0) < 0 and cell_value(grid, grid.seen, 0.5, 0.0)
    assert cell_value(grid, grid.evidence, 1.6, 0.0) == 0 and not cell_value(grid, grid.seen, 1.6, 0.0)
    # rays without a return clear up to the window's reach
    assert cell_value(grid, grid.evidence, -2.0, 0.0) < 0


def test_evidence_decays_with_its_time_constant_when_not_seen():
    settings = LocalPlannerSettings(planner_memory_s=10.0)
    grid = OccupancyGrid(settings)
    integrate(grid, Pose(0.0, 0.0, 0.0), WALL)
    before = grid.evidence.copy()
    blind = Scan(np.full(360, np.nan), -math.pi, 2 * math.pi / 360, 0.12, RANGE_MAX, 0.6 + 10.0)
    grid.integrate(blind, Pose(0.0, 0.0, 0.0))  # NaN rays say nothing: only the decay acts
    np.testing.assert_allclose(grid.evidence, before * math.exp(-1.0), rtol=1e-5, atol=1e-6)


def test_a_passing_robot_leaves_no_wall_behind():
    grid = OccupancyGrid()
    pose = Pose(0.0, 0.0, 0.0)
    for k in range(40):  # another robot crossing 1.2 m ahead at 0.22 m/s, scans at 5 Hz
        y = -1.5 + 0.22 * 0.2 * k
        grid.integrate(cast(pose, [], [(1.2, y, 0.105)], stamp=0.2 * k), pose)
    for k in range(5):  # then it is gone
        grid.integrate(cast(pose, [], [], stamp=8.0 + 0.2 * k), pose)
    assert not grid.occupied().any()


def test_a_robot_standing_still_becomes_an_obstacle():
    grid = OccupancyGrid()
    integrate(grid, Pose(0.0, 0.0, 0.0), [], [(1.2, 0.0, 0.105)], times=5)
    assert grid.occupied().any()


def test_inflation_makes_cells_within_the_lethal_distance_untraversable():
    planner = LocalPlanner()
    integrate(planner, Pose(0.0, 0.0, 0.0), WALL)
    clearance = planner.grid.clearance()
    cost = planner._cost(clearance)
    lethal = planner.s.planner_lethal
    assert np.all(np.isinf(cost[clearance < lethal])) and np.all(np.isfinite(cost[clearance >= lethal]))
    assert np.isinf(cell_value(planner.grid, cost, 0.9, 0.0)) and np.isfinite(cell_value(planner.grid, cost, 0.6, 0.0))
    # the soft cost rises toward the wall
    assert cell_value(planner.grid, cost, 0.6, 0.0) > cell_value(planner.grid, cost, 0.2, 0.0)


def test_in_the_open_the_subgoal_is_the_goal():
    planner = LocalPlanner()
    plan = planner.step(cast(Pose(0.0, 0.0, 0.0), []), Pose(0.0, 0.0, 0.0), (2.5, 1.0))
    assert plan.direct and np.allclose(plan.subgoal, (2.5, 1.0))


DOOR_WALL = [(0.5, -3.0, 0.5, 0.6), (0.5, 1.9, 0.5, 3.0)]  # a wall at x = 0.5 with a 1.3 m door at y 0.6..1.9


def test_the_search_finds_the_door_and_the_subgoal_leads_to_it():
    planner = LocalPlanner()
    pose = Pose(-1.0, -0.5, 0.0)
    integrate(planner, pose, DOOR_WALL)
    plan = planner.plan(np.array([pose.x, pose.y]), np.array([2.5, -0.5]))
    assert not plan.direct and plan.subgoal is not None
    crossing = plan.path[np.argmin(np.abs(plan.path[:, 0] - 0.5))]
    assert 0.6 + 0.2 <= crossing[1] <= 1.9 - 0.2  # through the door, off its edges
    assert plan.subgoal[1] > pose.y + 0.3  # heading up toward the door, not along the wall
    assert planner.line_free(np.array([pose.x, pose.y]), plan.subgoal, planner.grid.clearance())


def test_no_path_when_boxed_in():
    planner = LocalPlanner()
    pose = Pose(0.0, 0.0, 0.0)
    integrate(planner, pose, box(-1.0, -1.0, 1.0, 1.0))
    plan = planner.plan(np.array([0.0, 0.0]), np.array([3.0, 0.0]))
    assert plan.subgoal is None and len(plan.path) == 0


def test_search_returns_none_when_no_target_is_reachable():
    cost = np.ones((10, 10))
    cost[:, 5] = np.inf
    assert search(cost, (1, 1), np.array([[8, 8]]), np.zeros(1), 0.1) is None
    cells, total = search(cost[:, :5], (1, 1), np.array([[8, 3]]), np.zeros(1), 0.1)
    assert tuple(cells[0]) == (1, 1) and tuple(cells[-1]) == (8, 3)
    assert total == pytest.approx(0.1 * (2 * math.sqrt(2) + 5), rel=1e-6)


BLOCK = [(1.0, -0.8, 1.0, 0.8)]  # a wall across the straight line, symmetric about y = 0


def test_the_kept_path_does_not_flip_sides_on_a_small_asymmetry():
    goal = np.array([3.0, 0.0])

    def first_side(planner, y):
        pose = Pose(0.0, y, 0.0)
        integrate(planner, pose, BLOCK)
        plan = planner.plan(np.array([0.0, y]), goal)
        return np.sign(plan.path[np.argmin(np.abs(plan.path[:, 0] - 1.0)), 1])

    unbiased = LocalPlannerSettings(planner_right_bias=0.0)
    fresh_up, fresh_down = LocalPlanner(unbiased), LocalPlanner(unbiased)
    assert first_side(fresh_up, 0.12) > 0 and first_side(fresh_down, -0.12) < 0  # each picks its nearer side
    assert first_side(fresh_up, -0.12) > 0  # ...but having picked up, it keeps up


def test_of_two_equal_ways_around_the_search_takes_the_right_one():
    planner = LocalPlanner()
    integrate(planner, Pose(0.0, 0.0, 0.0), BLOCK)
    plan = planner.plan(np.array([0.0, 0.0]), np.array([3.0, 0.0]))
    assert plan.path[np.argmin(np.abs(plan.path[:, 0] - 1.0)), 1] < 0  # heading +x, the right is -y


def line_free_by_every_sample(planner: LocalPlanner, a, b, clearance, keep: float) -> bool:
    """line_free as it was before the window clipping: every half-cell sample of the whole segment."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    count = max(2, int(math.ceil(math.dist(a, b) / (0.5 * planner.grid.res))) + 1)
    points = a + np.linspace(0.0, 1.0, count)[:, None] * (b - a)
    own = planner.grid.cell_of(a[None])[0]
    at_a = clearance[own[0], own[1]] if planner.grid.inside(own) else np.inf
    near_floor = min(keep, planner.s.planner_lethal, at_a - 0.5 * math.sqrt(2.0) * planner.grid.res)
    floor = np.where(np.hypot(*(points - a).T) > keep, keep, near_floor)
    cells = planner.grid.cell_of(points)
    inside = planner.grid.inside(cells)
    cells, floor = cells[inside], floor[inside]
    return bool(np.all(clearance[cells[:, 0], cells[:, 1]] >= floor)) if len(cells) else True


COORDINATE = st.floats(-40.0, 40.0, allow_nan=False)


@hypothesis_settings(max_examples=60, deadline=None, database=None)
@given(ax=COORDINATE, ay=COORDINATE, bx=COORDINATE, by=COORDINATE, keep=st.sampled_from([0.0, 0.2, 0.35]))
def test_line_free_samples_only_the_window_and_answers_as_sampling_the_whole_line(ax, ay, bx, by, keep):
    planner = LocalPlanner()
    integrate(planner, Pose(0.0, 0.0, 0.0), box(-1.5, -1.5, 1.5, 1.5) + BLOCK, times=4)
    clearance = planner.grid.clearance()
    a, b = np.array([ax, ay]), np.array([bx, by])
    assert planner.line_free(a, b, clearance, keep) == line_free_by_every_sample(planner, a, b, clearance, keep)


HUGE = st.one_of(
    st.sampled_from([1e6, -1e9, 1e18, -1e18, 1e300, -1.7e308, 1.7e308, 5e-324]),
    st.floats(allow_nan=False, allow_infinity=False),
)


@hypothesis_settings(max_examples=40, deadline=None, database=None)
@given(gx=HUGE, gy=HUGE, px=HUGE, py=st.floats(-1e12, 1e12))
def test_an_absurd_goal_or_pose_allocates_nothing_big_and_gives_a_finite_subgoal(gx, gy, px, py):
    """A goal or pose of any finite size: no allocation over a few MB (a goal 1e6 m away used to
    make a line of 2e7 samples, 1e9 m a 211 GiB one), a plan in milliseconds, no NaN subgoal."""
    import tracemalloc

    planner = LocalPlanner()
    scan = cast(Pose(0.0, 0.0, 0.0), BLOCK)
    tracemalloc.start()
    try:
        for pose in (Pose(0.0, 0.0, 0.0), Pose(px, py, 0.5)):
            plan = planner.step(scan, pose, (gx, gy))
            assert plan.subgoal is None or np.isfinite(plan.subgoal).all(), plan
            planner._count = 0  # plan again on the next step
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 32 * 2**20, f"{peak / 2**20:.0f} MB for goal ({gx}, {gy}), pose ({px}, {py})"


def test_a_kept_path_whose_end_the_moving_window_left_inside_is_planned_afresh():
    """Goal beyond the window: a path ends on the window's border. Once the window has moved on
    with the robot, that end is an inside cell, and keeping the path (priced as straight on from
    its end) held a robot on it for 40 s; the plan must end on the current border again."""
    planner = LocalPlanner(LocalPlannerSettings(planner_right_bias=0.0))
    goal = np.array([20.0, 0.0])
    integrate(planner, Pose(-1.2, 0.0, 0.0), BLOCK)
    first = planner.plan(np.array([-1.2, 0.0]), goal)
    grid = planner.grid
    assert max(grid.cell_of(first.path[-1:])[0]) == grid.n - 1  # on the right-hand border
    robot = first.path[np.argmin(np.abs(first.path[:, 0] - 0.0))]  # on the path, the wall still ahead
    integrate(planner, Pose(float(robot[0]), float(robot[1]), 0.0), BLOCK, t0=1.0)
    old_end = grid.cell_of(first.path[-1:])[0]
    assert grid.inside(old_end) and max(old_end) < grid.n - 1  # the window moved on: the end is inside
    second = planner.plan(robot, goal)
    assert not second.direct
    assert max(grid.cell_of(second.path[-1:])[0]) == grid.n - 1
    assert math.dist(second.path[-1], first.path[-1]) > 0.5


def test_planner_after_command_plans_in_learn_and_the_next_step_steers_by_it():
    from benchmarks.controller import generate_sequence
    from robot_agent.controller import Controller
    from robot_agent.settings_cli import settings_from_overrides

    sequence = generate_sequence(80)
    controller = Controller(settings_from_overrides({"planner_after_command": True}), sequence.goal)
    calls = {"step": 0, "learn": 0}
    where = ["step"]
    planner_step = controller.planner.step

    def counted(*args, **kwargs):
        calls[where[0]] += 1
        return planner_step(*args, **kwargs)

    controller.planner.step = counted
    planned_before = None
    steered = 0
    for scan, pose in zip(sequence.scans, sequence.poses):
        where[0] = "step"
        result = controller.step(scan, pose, t=pose.stamp)
        expected = planned_before if planned_before is not None else tuple(sequence.goal[:2])  # nothing planned yet
        assert result.subgoal == expected, "a step steers by what was planned after the last command"
        steered += planned_before is not None
        where[0] = "learn"
        controller.learn()
        planned_before = controller.subgoal
    controller.close()
    assert calls["step"] == 0 and calls["learn"] == len(sequence.scans), calls
    assert steered > 0


def test_near_the_robot_a_line_of_sight_may_leave_an_obstacle_but_not_close_on_it():
    # tests/data/doorway_post_grid.npz: tb3_1's grid in robust doorway/000/p0 (tb3_burger, lm), the
    # robot 0.32 m from the lower door post's end. The line to a subgoal beyond the door passes
    # 0.14 m from the post within planner_lethal of the robot, where every cell used to be skipped:
    # the robot aimed into the post's barrier and stood there for 21 s.
    saved = np.load(Path(__file__).parent / "data" / "doorway_post_grid.npz")
    planner = LocalPlanner()
    grid = planner.grid
    grid.evidence, grid.seen, grid.origin_index = saved["evidence"], saved["seen"], saved["origin_index"]
    clearance = grid.clearance()
    robot, beyond, lethal = saved["robot"], saved["target"], planner.s.planner_lethal
    assert not planner.line_free(robot, beyond, clearance, lethal)  # past the post's end
    assert planner.line_free(robot, robot + [0.0, 0.5], clearance, lethal)  # up, along the post
    assert planner.line_free(robot, robot + [-0.8, 0.3], clearance, lethal)  # back, away from the post


def undirected_search(cost, start, targets, target_extra, res):
    """The search as it was: each undirected edge once (robot_agent.local_planner._NEIGHBOURS),
    scipy's undirected Dijkstra. The directed graph of search() must give its answer bit for bit."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    from robot_agent.local_planner import _NEIGHBOURS

    n0, n1 = cost.shape
    index = np.arange(n0 * n1).reshape(n0, n1)
    rows, cols, weights = [], [], []
    for di, dj, length in _NEIGHBOURS:
        a = index[max(0, -di) : n0 - max(0, di), max(0, -dj) : n1 - max(0, dj)].ravel()
        b = index[max(0, di) : n0 + min(0, di), max(0, dj) : n1 + min(0, dj)].ravel()
        w = 0.5 * (cost.ravel()[a] + cost.ravel()[b]) * length * res
        ok = np.isfinite(w)
        rows.append(a[ok]), cols.append(b[ok]), weights.append(w[ok])
    rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    graph = csr_matrix((np.maximum(weights, 1e-9), (rows, cols)), shape=(n0 * n1, n0 * n1))
    distances, predecessors = dijkstra(graph, directed=False, indices=int(index[start]), return_predecessors=True)
    return distances, predecessors


@hypothesis_settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), ties=st.booleans())
def test_the_search_answers_as_the_undirected_search_did_to_the_bit(seed, ties):
    """Uniform costs (ties everywhere: the order edges are relaxed in decides the path) or random
    ones, with walls of untraversable cells; the same path and total as undirected_search's."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    cost = np.ones((n, n)) if ties else 1.0 + rng.random((n, n)) * rng.choice([0.5, 3.0])
    cost[rng.random((n, n)) < rng.uniform(0.0, 0.35)] = np.inf
    start = (int(rng.integers(n)), int(rng.integers(n)))
    cost[start] = 1.0
    targets = rng.integers(0, n, size=(int(rng.integers(1, 3 * n)), 2))
    extra = rng.random(len(targets)) * (0.0 if ties else 1.0)
    found = search(cost, start, targets, extra, 0.05)
    distances, predecessors = undirected_search(cost, start, targets, extra, 0.05)
    flat = targets[:, 0] * n + targets[:, 1]
    totals = distances[flat] + extra
    if not np.isfinite(totals).any():
        assert found is None
        return
    cells, total = found
    assert total == float(totals[int(np.argmin(totals))])
    node, path = int(flat[int(np.argmin(totals))]), []
    while node >= 0:
        path.append(node)
        node = int(predecessors[node])
    assert [int(i) * n + int(j) for i, j in cells] == path[::-1]


def test_a_scan_marks_the_cells_its_sampled_points_fall_in():
    """integrate's free and hit cells are the cells of the points every half cell along each ray
    (as cell_of places them), computed here as an (R, D, 2) array of points."""
    grid = OccupancyGrid(LocalPlannerSettings())
    pose = Pose(0.31, -0.17, 0.7)
    scan = cast(pose, box(-1.2, -0.9, 1.4, 1.1) + WALL, circles=[(0.6, 0.5, 0.15)])
    grid.integrate(scan, pose)
    ranges, angles = np.asarray(scan.ranges), scan.angles + pose.theta
    hit = np.isfinite(ranges)
    reach = np.where(hit, ranges, scan.range_max)
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    step = 0.5 * grid.res
    free_end = np.where(hit, reach - 1.5 * grid.res, np.minimum(reach, 0.75 * grid.s.planner_window))
    d = np.arange(step, free_end.max() + step, step)
    points = np.array([pose.x, pose.y]) + (directions[:, None, :] * d[None, :, None])[d[None, :] <= free_end[:, None]]
    returns = np.array([pose.x, pose.y]) + directions[hit] * reach[hit, None]

    def cells(p):
        c = grid.cell_of(p)
        return {tuple(x) for x in c[grid.inside(c)]}

    marked = {tuple(x) for x in np.argwhere(grid.seen)}
    assert marked == cells(points) | cells(returns)
    assert {tuple(x) for x in np.argwhere(grid.evidence > 0)} == cells(returns)
