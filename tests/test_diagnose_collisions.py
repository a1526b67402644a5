"""evaluation.diagnose_collisions on two robots head on: the record and the verdict it draws from it."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.diagnose_collisions import (
    Trace,
    analyse,
    constraint_bounds,
    format_report,
    main,
    prototype_factory,
    robust_condition_factory,
    run_traced,
    summarize,
)
from world_server.scenario import parse_scenario

HEAD_ON = {
    "world": {"name": "head_on", "bounds": [-2.0, -1.0, 2.0, 1.0], "duration": 10.0},
    "robots": [
        {"name": "tb3_1", "start": [-1.0, 0.0, 0.0], "goal": [1.0, 0.0]},
        {"name": "tb3_2", "start": [1.0, 0.0, 3.14159265], "goal": [-1.0, 0.0]},
    ],
}


@pytest.fixture(scope="module")
def blind_trace() -> Trace:
    """no_barrier drives both robots straight into each other at top speed."""
    return run_traced(parse_scenario(HEAD_ON, "head_on"), "no_barrier")


def test_a_head_on_contact_is_reported_once_with_both_robots_driving(blind_trace):
    reports = analyse(blind_trace)
    assert len(reports) == 1
    r = reports[0]
    assert set(r.pair) == {"tb3_1", "tb3_2"}
    assert r.clearance_at < 0 <= r.clearance_before
    # each drove at the top speed straight at the other: 0.22 + 0.22 m/s
    assert r.closing_speed == pytest.approx(0.44, abs=0.01)
    assert all(d == pytest.approx(0.22, abs=0.01) for d in r.drive.values())
    # the other came 1.1 cm closer over the last step; no slack, no fallback: nothing a barrier let go
    assert all(m == pytest.approx(0.011, abs=0.001) for m in r.other_moved_step.values())
    assert not {"c", "e"} & set(r.causes)
    text = format_report(r) + "\n" + summarize(blind_trace, reports)
    assert "tb3_1 x tb3_2" in text and "closing 0.440 m/s" in text


def test_the_record_survives_save_and_load(blind_trace, tmp_path, capsys):
    path = tmp_path / "trace.pkl"
    blind_trace.save(path)
    assert main(["--load", str(path), "--brief"]) == 0
    out = capsys.readouterr().out
    assert "tb3_1 x tb3_2" in out and "1 robot-robot" in out


def test_the_scan_barrier_never_reads_safer_than_its_own_scan():
    """scan_cbf's smooth minimum is conservative: the h the controller used, at its own look-ahead
    point, is never above the exact h against the world its scan saw (the decomposition's anchor)."""
    trace = run_traced(parse_scenario(HEAD_ON, "head_on"), "scan_cbf", until=2.0)
    assert not trace.events
    k = np.arange(len(trace.commands))
    a, delta = trace.lookahead, trace.delta
    for i in range(2):
        j = 1 - i
        p = trace.poses[k, i, :2] + a * np.column_stack([np.cos(trace.poses[k, i, 2]), np.sin(trace.poses[k, i, 2])])
        exact = np.minimum(np.hypot(*(p - trace.poses[k, j, :2]).T) - 0.105, trace.obstacle_now[k, i]) - delta
        capped = np.minimum(exact, 0.95 - delta)  # the scan barrier's cap
        assert np.all(trace.h_now[k, i] <= capped + 1e-3)
        assert np.all(np.abs(trace.age[k, i]) < 1e-9)


def test_the_robust_condition_prototype_raises_only_the_barrier_rows():
    controller = robust_condition_factory(0.011)("scan_cbf", {}, (1.0, 0.0))
    try:
        for lbg, ubg in constraint_bounds(controller.nmpc):
            barrier_rows = np.isinf(ubg)
            assert int(barrier_rows.sum()) >= controller.nmpc.settings.horizon  # one per stage (and per track)
            assert np.all(lbg[barrier_rows] == 0.011)
            assert np.all(lbg[~barrier_rows] == 0.0)  # dynamics and the initial state: still equalities
    finally:
        controller.close()


def test_brake_on_slack_stops_a_robot_whose_solve_needed_slack():
    """With a threshold below any slack every solve counts as infeasible: nobody moves."""
    scenario = parse_scenario(HEAD_ON, "head_on")
    trace = run_traced(scenario, "scan_cbf", until=0.5, controller_factory=prototype_factory(brake_on_slack=-1.0))
    assert np.all(trace.commands == 0.0)
    assert set(trace.fallback.ravel()) == {"slack_brake"}
    moved = run_traced(scenario, "scan_cbf", until=0.5, controller_factory=prototype_factory(hold_depth=True))
    assert np.all(moved.commands[-1, :, 0] > 0.1)  # out of the band, hold depth is the plain condition
