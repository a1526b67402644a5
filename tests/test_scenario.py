"""Scenario loading: the format of docs/scenario.md, and errors that name the file, the key and what was expected."""

from __future__ import annotations

import copy

import pytest
from conftest import SCENARIOS

from world_server.scenario import ScenarioError, load_scenario, parse_scenario

GOOD = {
    "world": {
        "name": "t",
        "bounds": [-2.5, -2.5, 2.5, 2.5],
        "dt": 0.05,
        "duration": 90.0,
        "seed": 0,
        "mode": "lockstep",
    },
    "lidar": {"rays": 360, "range_min": 0.12, "range_max": 3.5, "noise_std": 0.0},
    "agent": {"horizon": 20},
    "obstacles": [
        {"shape": "circle", "center": [0.0, 0.8], "radius": 0.25},
        {"shape": "box", "center": [1.0, -1.0], "size": [0.4, 0.6], "yaw": 0.3},
        {
            "shape": "circle",
            "center": [-1.0, 0.0],
            "radius": 0.15,
            "waypoints": [[-1.0, 0.0], [1.0, 0.0]],
            "speed": 0.1,
            "motion": "pingpong",
        },
        {"shape": "polygon", "points": [[1.5, 1.5], [2.0, 1.5], [1.8, 2.0]]},
        {"shape": "segment", "points": [[-2.0, -2.0], [-1.0, -2.0]]},
    ],
    "robots": [
        {"name": "tb3_1", "start": [-2.0, 1.0, 0.0], "goal": [2.0, 0.5]},
        {"name": "tb3_2", "start": [2.0, -2.0, 3.14], "goal": [-2.0, 1.5, 0.0]},
    ],
}


def test_the_design_example_parses_into_typed_settings():
    s = parse_scenario(copy.deepcopy(GOOD), "good.toml")
    assert s.world.bounds == (-2.5, -2.5, 2.5, 2.5) and s.world.walls is True and s.world.mode == "lockstep"
    assert s.lidar.rays == 360 and s.agent == {"horizon": 20} and s.goal_tolerance == 0.1
    assert [o.shape for o in s.obstacles] == ["circle", "box", "circle", "polygon", "segment"]
    assert s.obstacles[2].moving and not s.obstacles[0].moving
    assert s.robots[1].goal == (-2.0, 1.5, 0.0) and s.source == "good.toml"


def test_defaults_are_the_lds01_and_the_paper():
    s = parse_scenario(
        {"world": {"bounds": [-1, -1, 1, 1]}, "robots": [{"name": "a", "start": [0, 0, 0], "goal": [0.5, 0.5]}]},
        "dir/minimal.toml",
    )
    assert (s.world.name, s.world.dt, s.world.duration, s.world.seed) == ("minimal", 0.05, 90.0, 0)
    assert (s.lidar.rays, s.lidar.range_min, s.lidar.range_max, s.lidar.noise_std) == (360, 0.12, 3.5, 0.0)


def broken(path: str, value=None, delete=False):
    """GOOD with one key (dotted path with [i] indices) replaced or deleted."""
    data = copy.deepcopy(GOOD)
    parts = path.replace("]", "").replace("[", ".").split(".")
    node = data
    for part in parts[:-1]:
        node = node[int(part)] if part.isdigit() else node[part]
    last = int(parts[-1]) if parts[-1].isdigit() else parts[-1]
    if delete:
        del node[last]
    else:
        node[last] = value
    return data


CASES = [
    # (what is broken, key the error must name, words of what was expected)
    (broken("colour", "red"), "colour", "unknown key"),
    (broken("world.gravity", 9.8), "world.gravity", "unknown key"),
    (broken("world.bounds", delete=True), "world.bounds", "missing"),
    (broken("world.bounds", [1, 2, 3]), "world.bounds", "[xmin, ymin, xmax, ymax]"),
    (broken("world.bounds", [1, 1, -1, -1]), "world.bounds", "xmin < xmax"),
    (broken("world.dt", "fast"), "world.dt", "a number"),
    (broken("world.dt", -0.05), "world.dt", "> 0"),
    (broken("world.seed", 1.5), "world.seed", "an integer"),
    (broken("world.mode", "turbo"), "world.mode", "lockstep, realtime"),
    (broken("world.walls", "yes"), "world.walls", "true or false"),
    (broken("lidar.rays", 0), "lidar.rays", "integer >= 4"),
    (broken("lidar.range_max", 0.1), "lidar.range_max", "range_min"),
    (broken("lidar.beams", 10), "lidar.beams", "unknown key"),
    (broken("agent.e_ref", -1.0), "agent.e_ref", "> 0"),
    (broken("obstacles[0].shape", "star"), "obstacles[0].shape", "circle, box, polygon, segment"),
    (broken("obstacles[0].radius", delete=True), "obstacles[0].radius", "missing"),
    (broken("obstacles[0].radius", True), "obstacles[0].radius", "a number"),
    (broken("obstacles[1].size", [0.4, 0.0]), "obstacles[1].size", "positive"),
    (broken("obstacles[1].radius", 0.3), "obstacles[1].radius", "unknown key"),
    (broken("obstacles[2].speed", 0.0), "obstacles[2].speed", "speed > 0"),
    (broken("obstacles[2].motion", "random"), "obstacles[2].motion", "loop, pingpong"),
    (broken("obstacles[3].points", [[0, 0], [1, 1]]), "obstacles[3].points", "3 or more"),
    (broken("obstacles[3].points", [[0, 0], [1, 1], [2, 2]]), "obstacles[3].points", "non-zero area"),
    (broken("obstacles[4].points[1]", [-2.0]), "obstacles[4].points[1]", "[x, y]"),
    (broken("robots", []), "robots", "at least 1"),
    (broken("robots[1].name", "tb3_1"), "robots[1].name", "duplicate"),
    (broken("robots[1].name", "3robot"), "robots[1].name", "ROS 2 name"),
    (broken("robots[0].start", [0.0, 0.0]), "robots[0].start", "[x, y, theta]"),
    (broken("robots[0].goal", [0.0, 0.0, 0.0, 0.0]), "robots[0].goal", "[x, y] or [x, y, theta]"),
    (broken("robots[0].speed", 1), "robots[0].speed", "unknown key"),
    (broken("robots[0].start", [3.0, 0.0, 0.0]), "robots[0].start", "out of bounds"),
    (broken("robots[0].start", [2.45, 0.0, 0.0]), "robots[0].start", "out of bounds"),
    (broken("robots[0].goal", [9.0, 0.0]), "robots[0].goal", "out of bounds"),
    (broken("robots[0].start", [0.0, 0.8, 0.0]), "robots[0].start", "overlaps obstacle:0"),
    (broken("robots[0].start", [1.0, -0.6, 0.0]), "robots[0].start", "overlaps obstacle:1"),
    (broken("robots[0].start", [-1.0, 0.2, 0.0]), "robots[0].start", "overlaps obstacle:2"),
    (broken("robots[0].start", [1.8, 1.7, 0.0]), "robots[0].start", "overlaps obstacle:3"),
    (broken("robots[0].start", [-1.5, -1.95, 0.0]), "robots[0].start", "overlaps obstacle:4"),
    (broken("robots[1].start", [-1.9, 1.0, 0.0]), "robots[1].start", "overlaps robot tb3_1"),
    (broken("robots[0].goal", [0.0, 0.6]), "robots[0].goal", "inside obstacle:0 or closer than the robot radius"),
    (broken("robots[0].goal", [1.0, -1.0]), "robots[0].goal", "inside obstacle:1"),
    (broken("robots[1].goal", [2.0, 0.55]), "robots[1].goal", "overlaps the goal of tb3_1"),
]


@pytest.mark.parametrize("data, key, expected", CASES, ids=[c[1] + ":" + c[2] for c in CASES])
def test_every_error_names_the_file_the_key_and_what_was_expected(data, key, expected):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, "deploy/scenarios/bad.toml")
    text = str(err.value)
    assert text.startswith(f"deploy/scenarios/bad.toml: {key}: "), text
    assert expected in text, text
    assert err.value.key == key


def test_a_file_that_is_not_toml_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[world\nbounds = 1")
    with pytest.raises(ScenarioError, match=r"broken\.toml: <file>: is not valid TOML"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="cannot be read"):
        load_scenario(tmp_path / "missing.toml")


def test_a_moving_obstacle_may_cross_a_goal_but_not_a_start():
    data = broken("robots[0].goal", [0.0, 0.0])  # on the moving circle's way, away from it at t = 0
    data["obstacles"][2]["center"] = [-1.0, 0.0]
    assert parse_scenario(data, "ok.toml").robots[0].goal == (0.0, 0.0)


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_deployed_scenario_loads(path):
    assert load_scenario(path).source == str(path)
