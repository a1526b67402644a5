"""The moving-obstacle tracker on synthetic scans: a crossing disc is tracked with its velocity, the
static wall beside it (settled in the grid) makes no track, a vanished obstacle is dropped, a
cluster counts as moving by the evidence of its cells (and is measured whole), and the NMPC gets the
nearest moving tracks within range; against a real occupancy grid the tracker tells a crossing disc
from a pillar."""

from __future__ import annotations

import numpy as np
from test_local_planner import cast

from robot_agent.local_planner import OccupancyGrid
from robot_agent.observation import Pose
from robot_agent.tracker import (
    Measurement,
    Tracker,
    TrackerSettings,
    cluster_parts,
    cluster_runs,
    measurements,
)

WALL = [(2.5, -2.0, 2.5, 2.0)]


def not_the_wall(points: np.ndarray) -> np.ndarray:
    """The static grid's evidence: the wall settled (6), everything else unknown (0)."""
    return np.where(points[:, 0] < 2.4, 0.0, 6.0)


def test_a_crossing_disc_is_tracked_with_its_velocity_and_the_wall_is_not():
    tracker, pose = Tracker(), Pose(0.0, 0.0, 0.0)
    for k in range(40):  # 2 s at 20 Hz, the disc at 0.15 m/s along +y, 1.5 m ahead
        t = 0.05 * k
        tracks = tracker.step(cast(pose, WALL, [(1.5, -0.5 + 0.15 * t, 0.15)], stamp=t), pose, not_the_wall)
    assert len(tracks) == 1
    np.testing.assert_allclose(tracks[0].velocity, (0.0, 0.15), atol=0.03)
    assert abs(tracks[0].position[1] - (-0.5 + 0.15 * 1.95)) < 0.05


def test_a_vanished_obstacle_is_dropped_after_its_lifetime():
    tracker, pose = Tracker(TrackerSettings(track_lifetime_s=0.5)), Pose(0.0, 0.0, 0.0)
    for k in range(10):
        tracker.step(cast(pose, [], [(1.0, 0.0, 0.15)], stamp=0.05 * k), pose, not_the_wall)
    assert tracker.tracks
    for k in range(12):
        tracker.step(cast(pose, [], [], stamp=0.5 + 0.05 * k), pose, not_the_wall)
    assert not tracker.tracks


def test_clusters_split_at_gaps_and_drop_specks():
    points = np.array([[0, 0], [0.05, 0], [0.1, 0], [1.0, 0], [1.05, 0], [1.1, 0], [1.15, 0], [3, 3]], float)
    found = measurements(points, lambda p: np.zeros(len(p)), TrackerSettings())
    parts = [points[:3], points[3:7]]  # the speck at (3, 3) is one return, fewer than track_min_points
    assert len(found) == len(parts)
    for m, part in zip(found, parts):
        np.testing.assert_array_equal(m.centre, part.mean(axis=0))


def test_cluster_runs_are_cluster_parts_in_one_array():
    """cluster_runs (the safety monitor's) gives cluster_parts' indices (the tracker's), wrapped
    scans (the last part joined in front of the first) included."""
    rng = np.random.default_rng(0)
    wrapped = 0
    for _ in range(300):
        points = np.cumsum(rng.normal(size=(int(rng.integers(0, 200)), 2)) * rng.uniform(0.01, 0.3), axis=0)
        if len(points) and rng.random() < 0.5:
            points = np.vstack([points, points[:1] + 0.01])
        parts = cluster_parts(points, 0.25)
        order, sizes = cluster_runs(points, 0.25)
        assert np.array_equal(sizes, [len(p) for p in parts])
        assert np.array_equal(order, np.concatenate(parts) if parts else [])
        wrapped += len(parts) > 0 and len(parts[0]) > 1 and parts[0][0] > parts[0][-1]
    assert wrapped > 50


def test_a_cluster_is_moving_by_the_evidence_of_its_cells_and_measured_whole():
    arc = np.column_stack([np.full(10, 2.0), np.linspace(-0.15, 0.15, 10)])  # 10 returns, 3.3 cm apart
    crossing = lambda points: np.where(points[:, 1] > 0.1, -1.0, 3.0)  # noqa: E731 - mean 2.2: not settled
    (m,) = measurements(arc, crossing, TrackerSettings())
    assert m.dynamic
    np.testing.assert_allclose(m.centre, (2.0, 0.0), atol=1e-12)  # the whole cluster, not its edge
    assert abs(m.radius - 0.15) < 1e-9
    (m,) = measurements(arc, lambda points: np.full(len(points), 6.0), TrackerSettings())
    assert not m.dynamic  # a saturated obstacle
    wall = np.column_stack([np.full(60, 2.0), np.linspace(-1.5, 1.5, 60)])
    assert measurements(wall, lambda points: np.zeros(len(points)), TrackerSettings()) == []


def test_each_cluster_is_moving_by_its_own_cells_among_specks_and_walls():
    """Clusters of one scan with different evidence, a speck and a wall between them: each mean
    is over that cluster's own returns (a mean 1.8 against 2.2 around the threshold 2)."""
    a = np.column_stack([np.full(5, 1.0), np.linspace(0.0, 0.1, 5)])  # settled at its upper end
    speck = np.array([[1.0, 0.6]])
    wall = np.column_stack([np.full(40, 1.0), np.linspace(1.2, 2.8, 40)])
    b = np.column_stack([np.full(5, 1.0), np.linspace(3.4, 3.5, 5)])  # settled at its lower end
    points = np.vstack([a, speck, wall, b])

    def evidence(p: np.ndarray) -> np.ndarray:
        """a's upper 2 of 5 returns at 4.5 (mean 1.8), b's lower 3 of 5 at 3.67 (2.2), the wall 6."""
        y = p[:, 1]
        return np.select([(y > 0.06) & (y < 0.2), (y > 1.1) & (y < 3.0), (y > 3.0) & (y < 3.46)], [4.5, 6.0, 3.67], 0.0)

    s = TrackerSettings(track_static_evidence=2.0)
    first, second = measurements(points, evidence, s)
    for m, part in ((first, a), (second, b)):
        np.testing.assert_allclose(m.centre, part.mean(axis=0), atol=1e-12)
        expected = float(np.mean(evidence(part))) < s.track_static_evidence
        assert m.dynamic == expected
    assert first.dynamic != second.dynamic  # the two clusters' own means lie on either side


def test_a_cluster_cut_by_something_in_front_is_left_out_and_each_cluster_is_measured_alone():
    """Two discs' arcs in one scan (rays in order): each is measured by its own returns; the far
    one is dropped once the ray beside its end returns nearer (it is seen past an occluder's edge)."""
    rays = np.arange(40)
    ranges = np.full(40, np.inf)
    ranges[5:12], ranges[20:28] = 1.0, 2.0
    angles = np.radians(rays - 20.0)
    ok = np.isfinite(ranges)
    points = np.column_stack([ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])])
    unknown = lambda p: np.zeros(len(p))  # noqa: E731
    near, far = measurements(points, unknown, TrackerSettings(), rays[ok], ranges)
    for m, idx in ((near, slice(0, 7)), (far, slice(7, 15))):
        np.testing.assert_allclose(m.centre, points[idx].mean(axis=0), atol=1e-12)
        assert abs(m.radius - np.max(np.hypot(*(points[idx] - m.centre).T))) < 1e-12
        assert m.dynamic
    ranges[28] = 1.5  # the ray just past the far arc's end: something nearer, not part of it (gap)
    ok = np.isfinite(ranges)
    points = np.column_stack([ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])])
    (kept,) = measurements(points, unknown, TrackerSettings(), rays[ok], ranges)
    np.testing.assert_allclose(kept.centre, near.centre, atol=1e-12)


def test_the_nmpc_gets_the_nearest_moving_tracks_within_range():
    tracker = Tracker(TrackerSettings(track_confirm=1, track_range=3.0, track_min_speed=0.05))
    found = [Measurement(np.array(c, float), 0.1, True) for c in [(1.0, 0.0), (2.0, 0.0), (5.0, 0.0), (0.0, 1.5)]]
    tracker.update(found, 0.0)
    for track, velocity in zip(tracker.tracks, [(0.2, 0), (0.2, 0), (0.2, 0), (0.01, 0)]):
        track.state[2:] = velocity
    assert [tr.ident for tr in tracker.moving(0.0, 0.0, slots=4)] == [0, 1]  # 5 m is out, 0.01 m/s is static
    assert [tr.ident for tr in tracker.moving(0.0, 0.0, slots=1)] == [0]


def test_against_a_real_grid_a_crossing_disc_is_tracked_and_a_pillar_is_not():
    grid, tracker, pose = OccupancyGrid(), Tracker(), Pose(0.0, 0.0, 0.0)
    pillar = (1.5, 1.2, 0.15)
    for k in range(60):  # 3 s at 20 Hz; the grid integrates at 5 Hz as the planner does
        t = 0.05 * k
        scan = cast(pose, WALL, [pillar, (1.8, -0.9 + 0.15 * t, 0.18)], stamp=t)
        tracks = tracker.step(scan, pose, grid.evidence_at) if grid.stamp is not None else []
        if k % 4 == 0:
            grid.integrate(scan, pose)
    moving = tracker.moving(0.0, 0.0, slots=4)
    assert len(moving) == 1 and len(tracks) >= 1
    np.testing.assert_allclose(moving[0].velocity, (0.0, 0.15), atol=0.04)
    assert abs(moving[0].position[1] - (-0.9 + 0.15 * 2.95)) < 0.15
