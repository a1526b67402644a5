"""Samples and labels on hand-made scans: positions, both labelings, and the special readings."""

import numpy as np
import pytest
from scans import scan_of

from robot_agent.observation import Pose, Scan
from robot_agent.sampling import SamplingSettings, nearest_distances, sample_scan

# Four rays: robot frame +x, +y, -x, -y. With the robot at (1, 2) heading +y (theta = pi/2),
# they point globally +y, -x, -y, +x.
POSE = Pose(1.0, 2.0, np.pi / 2, stamp=3.0)
SETTINGS = SamplingSettings(samples_per_ray=5, d_max=1.0, delta=0.2, label_clip=0.5, ray_stride=1)
D = np.array([0.2, 0.4, 0.6, 0.8, 1.0])


# ray 0 (+y) hits at 0.6; ray 1 (-x) has no return; ray 2 (-y) reads below range_min; ray 3 NaN.
SCAN = scan_of([0.6, np.inf, 0.05, np.nan], 3.0)


def rows(samples, ray):
    return slice(5 * ray, 5 * ray + 5)


def test_positions_follow_the_rays_and_invalid_rays_are_skipped():
    samples = sample_scan(SCAN, POSE, SETTINGS)
    assert len(samples) == 15  # the NaN ray has no samples
    np.testing.assert_allclose(samples.points[rows(samples, 0)], np.c_[np.ones(5), 2.0 + D], atol=1e-12)
    np.testing.assert_allclose(samples.points[rows(samples, 1)], np.c_[1.0 - D, np.full(5, 2.0)], atol=1e-12)
    np.testing.assert_allclose(samples.points[rows(samples, 2)], np.c_[np.ones(5), 2.0 - D], atol=1e-12)
    np.testing.assert_allclose(samples.distances, np.tile(D, 3))
    np.testing.assert_allclose(samples.origin, [1.0, 2.0])
    # the free ray has no return; the too-close ray returns at range_min
    np.testing.assert_allclose(samples.returns, [[1.0, 2.6], [1.0, 2.0 - 0.12]], atol=1e-12)
    assert samples.stamp == 3.0


def test_zero_and_negative_readings_are_invalid():
    samples = sample_scan(scan_of([0.0, -1.0, np.nan, 0.6], 3.0), POSE, SETTINGS)
    assert len(samples) == 5
    np.testing.assert_allclose(samples.points, np.c_[1.0 + D, np.full(5, 2.0)], atol=1e-12)


def test_paper_labels_exact():
    samples = sample_scan(SCAN, POSE, SamplingSettings(**{**SETTINGS.__dict__, "labeling": "paper"}))
    np.testing.assert_allclose(samples.labels[rows(samples, 0)], np.abs(D - 0.6) - 0.2, atol=1e-12)
    # no return: free up to d_max, clipped to label_clip instead of +inf
    np.testing.assert_allclose(samples.labels[rows(samples, 1)], np.full(5, 0.5))
    # below range_min: a return at range_min (0.12)
    np.testing.assert_allclose(samples.labels[rows(samples, 2)], np.minimum(np.abs(D - 0.12) - 0.2, 0.5), atol=1e-12)


def test_nearest_return_labels_exact():
    samples = sample_scan(SCAN, POSE, SETTINGS)
    returns = np.array([[1.0, 2.6], [1.0, 1.88]])
    expected = np.linalg.norm(samples.points[:, None, :] - returns[None], axis=2).min(axis=1) - 0.2
    np.testing.assert_allclose(samples.labels, np.minimum(expected, 0.5), atol=1e-3)
    # by hand: on the +y ray at d = 0.6 the sample is the return itself; at d = 0.2 it is 0.32 from
    # the too-close return behind the robot
    np.testing.assert_allclose(samples.labels[2], -0.2, atol=1e-3)
    np.testing.assert_allclose(samples.labels[0], 0.32 - 0.2, atol=1e-3)
    # the free ray (-x) is labelled by the other rays' returns, hypot(d, 0.12) - delta
    np.testing.assert_allclose(samples.labels[rows(samples, 1)], np.minimum(np.hypot(D, 0.12) - 0.2, 0.5), atol=1e-3)
    # the too-close return makes every point near the robot unsafe
    assert samples.labels[rows(samples, 2)][0] < 0


def test_a_scan_with_no_return_is_all_clipped_safe():
    for labeling in ("nearest_return", "paper"):
        settings = SamplingSettings(**{**SETTINGS.__dict__, "labeling": labeling})
        samples = sample_scan(scan_of([np.inf] * 4, 3.0), POSE, settings)
        np.testing.assert_array_equal(samples.labels, np.full(20, 0.5))


def test_paper_label_calls_a_point_beside_an_obstacle_safe_nearest_return_does_not():
    # 360 rays; one return 1 m ahead, every other ray free. The sample on the neighbouring ray at
    # 1 m is 1.7 cm from that return.
    ranges = np.full(360, np.inf)
    ranges[0] = 1.0
    scan = Scan(ranges, 0.0, np.deg2rad(1.0), 0.12, 3.5, stamp=0.0)
    pose = Pose(0.0, 0.0, 0.0)
    beside = 1 * 50 + 32  # ray 1, d = 1.5 * 33 / 50 = 0.99 m
    paper = sample_scan(scan, pose, SamplingSettings(samples_per_ray=50, labeling="paper", ray_stride=1))
    nearest = sample_scan(scan, pose, SamplingSettings(samples_per_ray=50, labeling="nearest_return", ray_stride=1))
    gap = np.linalg.norm(paper.points[beside] - [1.0, 0.0])
    assert gap < 0.03
    assert paper.labels[beside] == pytest.approx(0.75)  # "safe", 2 cm from the obstacle
    assert nearest.labels[beside] == pytest.approx(gap - 0.2, abs=1e-3) and nearest.labels[beside] < -0.15


def test_nearest_return_equals_brute_force_on_a_random_scan():
    rng = np.random.default_rng(4)
    ranges = rng.uniform(0.05, 4.0, 360)
    ranges[rng.random(360) < 0.2] = np.inf
    scan = Scan(ranges, -np.pi, np.deg2rad(1.0), 0.12, 3.5, stamp=0.0)
    pose = Pose(-0.4, 0.7, 2.0)
    samples = sample_scan(scan, pose)
    hits = np.clip(np.where(ranges > 3.5, np.inf, ranges), 0.12, None)
    angles = scan.angles + pose.theta
    finite = np.isfinite(hits)
    returns = np.c_[np.cos(angles), np.sin(angles)][finite] * hits[finite, None] + [pose.x, pose.y]
    brute = np.linalg.norm(samples.points[:, None, :] - returns[None], axis=2).min(axis=1) - 0.2
    np.testing.assert_allclose(samples.labels, np.minimum(brute, 0.75), atol=1e-3)


def test_nearest_distances_without_targets_is_inf():
    assert np.all(np.isinf(nearest_distances(np.zeros((3, 2)), np.zeros((0, 2)))))


def test_bad_settings_are_errors():
    with pytest.raises(ValueError, match="labeling"):
        SamplingSettings(labeling="signed")
    with pytest.raises(ValueError):
        SamplingSettings(samples_per_ray=0)
    with pytest.raises(ValueError, match="ray_stride"):
        SamplingSettings(ray_stride=0)


def test_a_ray_stride_samples_every_kth_valid_ray_labelled_by_every_return():
    # a NaN ray among the first ones: the stride counts valid rays, so ray 3 is skipped and the
    # sampled rays are valid rays 0, 2, 4, ... (scan rays 0, 2, 5, 7, ...)
    scan, pose = next(cluttered_scans())
    ranges = scan.ranges.copy()
    ranges[3] = np.nan
    scan = Scan(ranges, scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max, stamp=0.0)
    for labeling in ("nearest_return", "paper"):
        every = sample_scan(scan, pose, SamplingSettings(labeling=labeling, ray_stride=1))
        for stride in (2, 3):
            settings = SamplingSettings(labeling=labeling, ray_stride=stride)
            negative = sample_scan(scan, pose, settings).negative_labels()  # before any full labels
            strided = sample_scan(scan, pose, settings)
            s = SamplingSettings().samples_per_ray
            rows = (np.arange(0, len(every) // s, stride)[:, None] * s + np.arange(s)).ravel()
            np.testing.assert_array_equal(strided.points, every.points[rows])
            np.testing.assert_array_equal(strided.distances, every.distances[rows])
            np.testing.assert_array_equal(strided.returns, every.returns)  # every ray's return
            np.testing.assert_allclose(strided.labels, every.labels[rows], atol=1e-6)
            np.testing.assert_array_equal(negative, np.minimum(strided.labels, 0.0))


def cluttered_scans():
    rng = np.random.default_rng(11)
    open_room = np.full(360, 3.0) / np.maximum(np.abs(np.cos(np.deg2rad(np.arange(360)))), 0.5)
    for ranges in (open_room, *(rng.uniform(0.05, 4.0, 360) for _ in range(3))):
        ranges = ranges.copy()
        ranges[rng.random(360) < 0.2] = np.inf
        yield Scan(ranges, -np.pi, np.deg2rad(1.0), 0.12, 3.5, stamp=0.0), Pose(-0.4, 0.7, 2.0)


def test_labels_computed_in_part_are_the_full_labels():
    # negative_labels (only the returns within delta of a sample's distance) is min(labels, 0)
    # bitwise; labels_at a subset equals labels there; windowed full labels equal the brute force
    settings = SamplingSettings()
    for scan, pose in cluttered_scans():
        full = sample_scan(scan, pose, settings).labels
        part = sample_scan(scan, pose, settings)
        np.testing.assert_array_equal(part.negative_labels(), np.minimum(full, 0.0))
        idx = np.random.default_rng(0).integers(len(part), size=300)
        np.testing.assert_allclose(part.labels_at(idx), full[idx], atol=1e-6)
        assert part.label_ms > 0
        np.testing.assert_array_equal(part.labels, full)
        # once all labels exist, the parts are read from them
        np.testing.assert_array_equal(part.labels_at(idx), full[idx])


def test_windowed_labels_equal_every_return_labels():
    from robot_agent.sampling import nearest_return_labels

    settings = SamplingSettings()
    for scan, pose in cluttered_scans():
        samples = sample_scan(scan, pose, settings)
        local = samples.points - samples.origin
        returns = samples.returns - samples.origin
        near = np.hypot(*returns.T) <= settings.d_max + settings.delta + settings.label_clip
        np.testing.assert_array_equal(samples.labels, nearest_return_labels(local, returns[near], settings))
