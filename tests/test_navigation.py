"""Navigation through a local minimum end to end: deploy/scenarios/u_trap.toml through `nmpc-lbf run`
(router, world, agent, recorder as real processes), checked from the MCAP: the robot reached its goal,
no collision, and its agent published the local planner's subgoal (nmpc/subgoal), which left the
straight line to the goal (the cup is across it)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import tomllib

import numpy as np
import pytest
from conftest import REPO
from nmpc_log.rundata import load_run

from nmpc_lbf.processes import nmpc_lbf_command

SCENARIO = REPO / "deploy" / "scenarios" / "u_trap.toml"
E_REF = 0.1

pytestmark = pytest.mark.integration


def _stop(process: subprocess.Popen) -> None:
    """The launcher and everything it started: SIGINT (it stops its children), then SIGKILL the group."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait(5)


def test_u_trap_through_nmpc_lbf_run_reaches_the_goal_around_the_cup(tmp_path):
    out = tmp_path / "run"
    process = subprocess.Popen(
        [*nmpc_lbf_command("run", str(SCENARIO), "--out", str(out), "--quiet")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = process.communicate(timeout=900)
    finally:
        _stop(process)
    assert process.returncode == 0, f"run exited {process.returncode}:\n{stdout}\n{stderr}"

    scenario = tomllib.loads(SCENARIO.read_text())
    run = load_run(out / "run.mcap")
    assert not [e for e in run.events if e.kind == "collision"]
    assert [e.detail for e in run.events if e.kind == "run_finished"] == ["all_reached"]
    for robot in scenario["robots"]:
        name, goal, start = robot["name"], robot["goal"][:2], robot["start"][:2]
        traj = run.ground_truth[name]
        assert math.hypot(traj.x[-1] - goal[0], traj.y[-1] - goal[1]) <= E_REF
        subgoals = run.subgoals.get(name)
        assert subgoals is not None and len(subgoals) > 100, "nmpc/subgoal was not recorded"
        assert run.local_paths.get(name), "nmpc/local_path was not recorded"
        # Around the cup: some subgoal lay well off the straight line from start to goal.
        line = np.subtract(goal, start) / math.dist(goal, start)
        rel = subgoals[:, 1:] - np.asarray(start)
        offsets = np.abs(line[0] * rel[:, 1] - line[1] * rel[:, 0])
        assert offsets.max() > 0.5
