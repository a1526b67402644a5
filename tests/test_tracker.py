"""The moving-obstacle tracker on synthetic scans: a crossing disc is tracked with its velocity, the
static wall beside it (free in the grid: no) makes no track, and a vanished obstacle is dropped."""

from __future__ import annotations

import numpy as np
from test_local_planner import cast

from robot_agent.observation import Pose
from robot_agent.tracker import Tracker, TrackerSettings, clusters

WALL = [(2.5, -2.0, 2.5, 2.0)]


def not_the_wall(points: np.ndarray) -> np.ndarray:
    return points[:, 0] < 2.4  # the static grid holds the wall as occupied, everything else as free


def test_a_crossing_disc_is_tracked_with_its_velocity_and_the_wall_is_not():
    tracker, pose = Tracker(), Pose(0.0, 0.0, 0.0)
    for k in range(40):  # 2 s at 20 Hz, the disc at 0.15 m/s along +y, 1.5 m ahead
        t = 0.05 * k
        tracks = tracker.step(cast(pose, WALL, [(1.5, -0.5 + 0.15 * t, 0.15)], stamp=t), pose, not_the_wall)
    assert len(tracks) == 1
    np.testing.assert_allclose(tracks[0].velocity, (0.0, 0.15), atol=0.03)
    assert abs(tracks[0].position[1] - (-0.5 + 0.15 * 1.95)) < 0.05


def test_a_vanished_obstacle_is_dropped_after_its_lifetime():
    tracker, pose = Tracker(TrackerSettings(lifetime_s=0.5)), Pose(0.0, 0.0, 0.0)
    for k in range(10):
        tracker.step(cast(pose, [], [(1.0, 0.0, 0.15)], stamp=0.05 * k), pose, not_the_wall)
    assert tracker.tracks
    for k in range(12):
        tracker.step(cast(pose, [], [], stamp=0.5 + 0.05 * k), pose, not_the_wall)
    assert not tracker.tracks


def test_clusters_split_at_gaps_and_drop_specks():
    points = np.array([[0, 0], [0.05, 0], [0.1, 0], [1.0, 0], [1.05, 0], [1.1, 0], [1.15, 0], [3, 3]], float)
    parts = clusters(points, TrackerSettings())
    assert [len(p) for p in parts] == [3, 4]
