"""LiDAR ray casting against hand-computed ranges for every shape, and against a brute-force reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from world_server.raycast import cast_rays
from world_server.scenario import parse_scenario
from world_server.sim import World

FAR = {"bounds": [-10.0, -10.0, 10.0, 10.0], "walls": False}


def world_with(obstacles, robots=None, world=None, lidar=None):
    data = {
        "world": {**FAR, **(world or {})},
        "obstacles": obstacles,
        "robots": robots or [{"name": "tb3_1", "start": [0.0, 0.0, 0.0], "goal": [-1.0, -1.0]}],
    }
    if lidar:
        data["lidar"] = lidar
    return World(parse_scenario(data, "test.toml"))


def ranges_of(world, robot="tb3_1"):
    return world.observe()[robot].ranges


def test_circle_straight_ahead_and_tangent():
    r = ranges_of(world_with([{"shape": "circle", "center": [2.0, 0.0], "radius": 0.5}]))
    assert r.dtype == np.float32 and r.shape == (360,)
    assert r[0] == pytest.approx(1.5, abs=1e-6)
    # beam 10 degrees: t = d cos(a) - sqrt(r^2 - d^2 sin^2(a))
    a = math.radians(10)
    assert r[10] == pytest.approx(2 * math.cos(a) - math.sqrt(0.25 - 4 * math.sin(a) ** 2), abs=1e-6)
    assert r[15] == np.inf  # asin(0.5 / 2) = 14.5 degrees: beam 15 misses
    assert np.isinf(r[20:340]).all()


def test_rotated_box():
    # a unit square turned by 45 degrees, centred 2 m ahead: its near corner is at x = 2 - sqrt(2)/2
    r = ranges_of(world_with([{"shape": "box", "center": [2.0, 0.0], "size": [1.0, 1.0], "yaw": math.pi / 4}]))
    assert r[0] == pytest.approx(2 - math.sqrt(0.5), abs=1e-6)
    # beam 5 degrees hits the upper face through that corner, the line y = x - c
    a = math.radians(5)
    c = 2 - math.sqrt(0.5)
    assert r[5] == pytest.approx(c / (math.cos(a) - math.sin(a)), abs=1e-6)


def test_box_behind_the_robot_follows_the_heading():
    world = world_with(
        [{"shape": "box", "center": [0.0, -1.0], "size": [0.4, 0.2]}],
        robots=[{"name": "tb3_1", "start": [0.0, 0.0, math.pi / 2], "goal": [1.0, 1.0]}],
    )
    r = ranges_of(world)
    assert r[180] == pytest.approx(0.9, abs=1e-6)  # heading +y: beam 180 points at -y
    assert r[0] == np.inf


def test_polygon_and_segment():
    r = ranges_of(
        world_with(
            [
                {"shape": "polygon", "points": [[1.0, -1.0], [2.0, 0.0], [1.0, 1.0]]},  # its edge x = 1 faces the robot
                {"shape": "segment", "points": [[-1.0, 1.5], [1.0, 1.5]]},
            ]
        )
    )
    assert r[0] == pytest.approx(1.0, abs=1e-6)
    assert r[30] == pytest.approx(1.0 / math.cos(math.radians(30)), abs=1e-6)
    assert r[90] == pytest.approx(1.5, abs=1e-6)
    assert r[90 + 30] == pytest.approx(1.5 / math.cos(math.radians(30)), abs=1e-6)
    assert r[180] == np.inf and r[270] == np.inf


def test_boundary_walls_unless_disabled():
    robots = [{"name": "tb3_1", "start": [0.5, 0.0, 0.0], "goal": [-1.0, -1.0]}]
    walled = world_with([], robots=robots, world={"bounds": [-2.0, -2.0, 2.0, 2.0], "walls": True})
    r = ranges_of(walled)
    assert r[0] == pytest.approx(1.5, abs=1e-6) and r[90] == pytest.approx(2.0, abs=1e-6)
    assert r[180] == pytest.approx(2.5, abs=1e-6) and r[270] == pytest.approx(2.0, abs=1e-6)
    open_world = world_with([], robots=robots, world={"bounds": [-2.0, -2.0, 2.0, 2.0], "walls": False})
    assert np.isinf(ranges_of(open_world)).all()


def test_other_robots_bodies_are_seen_but_not_ones_own():
    robots = [
        {"name": "tb3_1", "start": [0.0, 0.0, 0.0], "goal": [-1.0, -1.0]},
        {"name": "tb3_2", "start": [1.0, 0.0, 2.0], "goal": [3.0, 3.0]},
    ]
    world = world_with([], robots=robots)
    assert ranges_of(world, "tb3_1")[0] == pytest.approx(1.0 - 0.105, abs=1e-6)
    r2 = ranges_of(world, "tb3_2")  # heading 2 rad: tb3_1 is at bearing pi - 2
    assert r2[round(math.degrees(math.pi - 2.0))] == pytest.approx(0.895, abs=2e-3)
    assert np.isfinite(r2).sum() < 30


def test_moving_obstacle_at_a_known_time():
    world = world_with(
        [
            {
                "shape": "circle",
                "center": [2.0, -2.0],
                "radius": 0.2,
                "waypoints": [[2.0, 2.0]],
                "speed": 0.5,
                "motion": "pingpong",
            }
        ]
    )
    assert ranges_of(world)[0] == np.inf
    for _ in range(80):  # 4 s at 0.5 m/s: the centre is at (2, 0)
        world.step({})
    assert world.t == pytest.approx(4.0)
    assert ranges_of(world)[0] == pytest.approx(1.8, abs=1e-6)
    for _ in range(160):  # 4 more s to the far end and 4 back: again at (2, 0)
        world.step({})
    assert ranges_of(world)[0] == pytest.approx(1.8, abs=1e-6)


def test_spinning_bar_at_a_known_time():
    world = world_with([{"shape": "box", "center": [2.0, 0.0], "size": [0.1, 1.0], "spin": math.pi / 4}])
    assert ranges_of(world)[0] == pytest.approx(1.95, abs=1e-6)  # the bar stands across the beam
    for _ in range(40):  # 2 s at pi/4 rad/s: turned by 90 degrees, now along the beam
        world.step({})
    assert ranges_of(world)[0] == pytest.approx(1.5, abs=1e-6)


def test_range_limits_follow_rep_117():
    world = world_with(
        [
            {"shape": "circle", "center": [0.31, 0.0], "radius": 0.2},
            {"shape": "circle", "center": [-4.0, 0.0], "radius": 0.4},
        ],
        lidar={"range_min": 0.12, "range_max": 3.5},
    )
    r = ranges_of(world)
    assert r[0] == -np.inf  # a return at 0.11 m < range_min: too close
    assert r[180] == np.inf  # the return at 3.6 m is beyond range_max
    world_far = world_with([{"shape": "circle", "center": [-3.8, 0.0], "radius": 0.4}])
    assert ranges_of(world_far)[180] == pytest.approx(3.4, abs=1e-6)


def test_noise_is_seeded_and_deterministic():
    obstacles = [{"shape": "circle", "center": [1.0, 0.0], "radius": 0.3}]
    a = ranges_of(world_with(obstacles, world={"seed": 3}, lidar={"noise_std": 0.01}))
    b = ranges_of(world_with(obstacles, world={"seed": 3}, lidar={"noise_std": 0.01}))
    c = ranges_of(world_with(obstacles, world={"seed": 4}, lidar={"noise_std": 0.01}))
    np.testing.assert_array_equal(a, b)
    assert a[0] != c[0] and abs(a[0] - 0.7) < 0.06
    assert np.isinf(a[90])


def brute_force(origins, headings, rays, range_max, circles, edges):
    out = np.full((len(origins), rays), np.inf)
    for n, (o, h) in enumerate(zip(origins, headings)):
        for k in range(rays):
            d = np.array([math.cos(h + k * 2 * math.pi / rays), math.sin(h + k * 2 * math.pi / rays)])
            best = math.inf
            for cx, cy, r in circles:
                q = np.array([cx, cy]) - o
                b, c = q @ d, q @ q - r * r
                if c <= 0:
                    best = 0.0
                elif b * b - c >= 0 and b - math.sqrt(b * b - c) >= 0:
                    best = min(best, b - math.sqrt(b * b - c))
            for x1, y1, x2, y2 in edges:
                e, q = np.array([x2 - x1, y2 - y1]), np.array([x1, y1]) - o
                den = d[0] * e[1] - d[1] * e[0]
                if abs(den) > 1e-12:
                    t, s = (q[0] * e[1] - q[1] * e[0]) / den, (q[0] * d[1] - q[1] * d[0]) / den
                    if t >= 0 and 0 <= s <= 1:
                        best = min(best, t)
            out[n, k] = best if best <= range_max else math.inf
    return out


@pytest.mark.parametrize("seed", range(4))
def test_batched_casting_equals_a_ray_by_ray_reference(seed):
    rng = np.random.default_rng(seed)
    origins, headings = rng.uniform(-2, 2, (3, 2)), rng.uniform(-4, 4, 3)
    circles = np.column_stack([rng.uniform(-2, 2, (6, 2)), rng.uniform(0.05, 0.4, 6)])
    edges = rng.uniform(-2.5, 2.5, (8, 4))
    got = cast_rays(origins, headings, 90, 3.0, circles, edges)
    want = brute_force(origins, headings, 90, 3.0, circles, edges)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=1e-9)
