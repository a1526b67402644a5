"""Closed loop in one process (the evaluation's episode runner: World + Controller in lockstep, no
Zenoh): the learned barrier condition is what keeps the robot safe."""

from __future__ import annotations

import pytest
import torch

from evaluation.episode import run_episode
from world_server.scenario import load_scenario

torch.set_num_threads(1)

# One robot, two circular obstacles each overlapping the straight line start -> goal.
TWO_CIRCLES = """
[world]
name = "two_circles"
bounds = [-2.0, -1.2, 2.0, 1.2]
dt = 0.05
duration = 40.0
seed = 0
mode = "lockstep"

[[obstacles]]
shape = "circle"
center = [-0.45, 0.08]
radius = 0.2

[[obstacles]]
shape = "circle"
center = [0.55, -0.08]
radius = 0.2

[[robots]]
name = "tb3_1"
start = [-1.5, 0.0, 0.0]
goal = [1.5, 0.0]
"""


# The right-hand-rule detour reads the learned barrier, the local planner steers round what the
# scans show and the safety monitor stops short of them; all are off in both runs so that the
# barrier condition is the only difference.
NO_DETOUR = {"detour_angle": 0.0, "planner": "none", "safety_monitor": False}


@pytest.fixture
def two_circles(tmp_path):
    path = tmp_path / "two_circles.toml"
    path.write_text(TWO_CIRCLES)
    return path


def test_robot_passes_two_circles_and_reaches_goal_with_positive_clearance(two_circles):
    outcome = run_episode(load_scenario(two_circles), "nmpc_lbf", overrides=NO_DETOUR)
    robot = outcome.tracks["tb3_1"]
    assert robot.reached and not robot.collided, outcome.table()
    assert robot.min_clearance_obstacle > 0.0, outcome.table()
    assert robot.final_error() <= 0.1
    assert robot.started_moving_s is not None and robot.started_moving_s > 0.0  # held still while learning


def test_same_run_without_the_barrier_condition_collides(two_circles):
    outcome = run_episode(load_scenario(two_circles), "nmpc_lbf", overrides={**NO_DETOUR, "barrier_condition": False})
    robot = outcome.tracks["tb3_1"]
    assert robot.collided, outcome.table()
    assert robot.min_clearance_obstacle < 0.0


def test_the_stall_cut_off_ends_an_episode_early_only_when_asked(two_circles):
    """The safety monitor holds a blind robot in front of the first circle: with stall_s the episode
    ends early as a timeout, ended "stalled"; without (the default) it runs its whole duration."""
    from evaluation.episode import EpisodeSettings

    scenario = load_scenario(two_circles)
    cut = run_episode(scenario, "no_barrier:safety_monitor=true", EpisodeSettings(stall_s=2.0))
    assert cut.metrics["outcome"] == "timeout" and cut.metrics["ended"] == "stalled"
    assert cut.metrics["sim_time_s"] < 15.0 and cut.metrics["collisions"] == 0
    assert cut.metrics["monitor_interventions"] > 0
    full = run_episode(scenario, "no_barrier:safety_monitor=true", until=16.0)
    assert full.metrics["ended"] != "stalled" and full.metrics["sim_time_s"] == pytest.approx(16.0)


HEAD_ON = """
[world]
name = "head_on"
bounds = [-1.5, -1.0, 1.5, 1.0]
dt = 0.05
duration = 10.0
mode = "lockstep"

[[robots]]
name = "tb3_1"
start = [-0.6, 0.0, 0.0]
goal = [0.9, 0.0]

[[robots]]
name = "tb3_2"
start = [0.6, 0.0, 3.14159]
goal = [-0.9, 0.0]
"""


def test_a_robot_robot_contact_counts_as_one_collision_as_in_summary_json(tmp_path):
    path = tmp_path / "head_on.toml"
    path.write_text(HEAD_ON)
    run = run_episode(load_scenario(path), "no_barrier")
    assert all(track.collided for track in run.tracks.values())  # both robots report it
    assert run.metrics["outcome"] == "collision" and run.metrics["collisions"] == 1
