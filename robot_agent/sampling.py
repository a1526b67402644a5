"""Algorithm 2 of the paper: points sampled along the LiDAR rays, labelled with the barrier value.

S samples per ray at d = d_max * s / S, s = 1..S, at x_c + R(theta) d (cos a, sin a) in the
global frame, on every `ray_stride`-th valid ray (the paper's: every ray); h >= 0 means safe,
h < 0 unsafe. Two labelings (`SamplingSettings.labeling`):

- "paper": h = |d - d_lidar| - delta along each ray alone (the paper's Eq. 2). It is not a
  function of position: a point on a ray that just misses an obstacle is labelled safe 1 cm
  beside it, and near the robot the rays contradict each other. Kept for comparison.
- "nearest_return" (default): h = (distance from the sample to the nearest LiDAR return) - delta,
  a function of position (the distance field of the returns), so the rays agree. In closed loop
  on scenario1_static it reached the goal where "paper" collided (docs/decisions.md).

Decisions on readings (REP-117):
- +inf, or finite above range_max: no return, the ray is free up to d_max. Labels are clipped
  above at label_clip, so a free ray neither teaches "infinitely safe" nor draws a phantom ring.
- -inf, or 0 < range < range_min: something is closer than the sensor can measure: a return at
  range_min.
- NaN, 0 and negative: invalid, the ray is skipped (no samples, no return).
- Returns farther than d_max + delta + label_clip cannot change a clipped label, so they are
  dropped: the result is exactly the full computation.
- Behind an obstacle both labelings call the unseen space safe once it is farther than delta from
  a return: the unsafe band in front of every return is what keeps the robot out.

Speed: nearest_return labels by a blocked float32 |a|^2 + |b|^2 - 2ab distance (error < 2e-4 m)
per group of sample distances, with only the returns that can give a label below label_clip.
Labels are computed when first asked for (`Samples`), all, a subset, or min(h, 0) alone (which the
returns within delta of a sample's distance decide); the learner labels every scan in full.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from robot_agent.observation import Pose, Scan

Labeling = Literal["nearest_return", "paper"]

#: Elements of the (targets x points) block in the nearest-return distance (keeps it in cache).
_DISTANCE_BLOCK_ELEMENTS = 160_000
#: Metres added to the clipping distance before a bound may call a label clipped: five times the
#: float32 distance's error, so a label given by the bound is the one the full computation gives.
_BOUND_MARGIN = 1e-3
#: Sample distances per group in nearest_return_negative_labels (each group its window of returns).
_NEGATIVE_GROUP_COLUMNS = 5
#: The same for the full labels (a wider window: delta + label_clip).
_LABEL_GROUP_COLUMNS = 10


@dataclass(frozen=True)
class SamplingSettings:
    """How the scan is turned into labelled training samples. Defaults: the paper / docs/settings.md."""

    samples_per_ray: int = 25
    """S, samples per ray, at d = d_max * s / S for s = 1..S.
    The paper's S is 50 (`--method paper`); 25 labels and judges half as many samples."""
    d_max: float = 1.5
    """Sampling range along each ray, m.
    Independent of the LiDAR's range_max (docs/settings.md)."""
    delta: float = 0.2
    """Half width of the unsafe band around a return, m.
    It must exceed the robot's radius (0.105 m)."""
    ray_stride: int = 2
    """Samples on every ray_stride-th valid ray.
    2 labels and judges half as many samples (2.6 -> 5.2 cm apart at d_max with a 1-degree LiDAR); the paper's is 1."""
    labeling: Labeling = "nearest_return"
    """Labels: distance to the returns, or per ray.
    "nearest_return": the distance to the returns minus delta; "paper": the paper's per-ray labels."""
    label_clip: float = 0.75
    """Upper clip of the labels, m.
    Far from everything is just "safe"."""

    def __post_init__(self) -> None:
        if self.samples_per_ray < 1:
            raise ValueError(f"samples_per_ray must be >= 1, got {self.samples_per_ray}")
        if self.ray_stride < 1:
            raise ValueError(f"ray_stride must be >= 1, got {self.ray_stride}")
        if not (self.d_max > 0 and self.delta > 0 and self.label_clip > 0):
            raise ValueError("d_max, delta and label_clip must be positive")
        if self.labeling not in ("nearest_return", "paper"):
            raise ValueError(f"labeling must be 'nearest_return' or 'paper', got {self.labeling!r}")


@dataclass(frozen=True, eq=False)
class Samples:
    """Labelled samples of one scan. N = (sampled rays) x S; rows ray by ray, near to far.

    The labels are computed when first asked for, and only as far as asked: `labels` (all of
    them), `labels_at(idx)` (a subset) or `negative_labels()` (min(h, 0), which only the returns
    that can make a sample unsafe decide). A learner whose network already fits the scan checks
    it on a few hundred samples and never pays for the rest (robot_agent.barrier, fit_check).
    """

    points: np.ndarray
    """(N, 2) global positions, metres."""
    distances: np.ndarray
    """(N,) distance of each sample from the robot (the scan origin), metres."""
    origin: np.ndarray
    """(2,) the robot's position at the scan (the scan origin), global frame."""
    returns: np.ndarray
    """(M, 2) global positions of the LiDAR returns used for labelling."""
    stamp: float
    """The scan's stamp, seconds."""
    _labeler: _Labeler = field(repr=False)

    @property
    def labels(self) -> np.ndarray:
        """(N,) barrier labels h, >= 0 safe (computed on first use, then kept)."""
        return self._labeler.labels()

    def labels_at(self, idx: np.ndarray) -> np.ndarray:
        """labels[idx], computing only those (equal to the full computation within float32 rounding)."""
        return self._labeler.labels_at(np.asarray(idx))

    def negative_labels(self) -> np.ndarray:
        """(N,) min(labels, 0): exact where a sample is unsafe, 0 where it is safe; cheaper than labels."""
        return self._labeler.negative_labels()

    @property
    def label_ms(self) -> float:
        """Wall time spent labelling so far, milliseconds (the rest of sample_scan is geometry)."""
        return self._labeler.label_ms

    def __len__(self) -> int:
        return len(self.distances)


@dataclass(frozen=True)
class _Rays:
    angles: np.ndarray  # global angles of the valid rays
    hit_ranges: np.ndarray  # range of the return, +inf where the ray has none


def _valid_rays(scan: Scan, pose: Pose) -> _Rays:
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    angles = scan.angles + pose.theta
    # NaN, 0 and negative finite readings are invalid; -inf is "too close" (REP-117).
    valid = (ranges > 0) | (ranges == -np.inf)
    ranges, angles = ranges[valid], angles[valid]
    hit = np.where(ranges > scan.range_max, np.inf, ranges)
    hit = np.where(hit < scan.range_min, scan.range_min, hit)  # includes -inf
    return _Rays(angles, hit)


def nearest_distances(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Euclidean distance from each of points (N, 2) to the nearest of targets (M, 2); inf if M = 0.

    |a|^2 + |b|^2 - 2 a.b in float32, blocked: per block of points one BLAS product of the
    targets' (-2 bx, -2 by, |b|^2) by the points augmented with a 1, (x, y, 1) as columns, which
    gives |b|^2 - 2 a.b as an (M, block) array whose column minimum (an elementwise minimum of
    its rows, the fast direction of a numpy reduction) is the block's, instead of an (N, M, 2)
    temporary. Coordinates should be small (relative to the robot): the cancellation error is
    then below 2e-4 m, and only where the distance itself is near zero.
    """
    if len(targets) == 0:
        return np.full(len(points), np.inf)
    points = np.asarray(points)
    augmented = np.ones((3, len(points)), dtype=np.float32)
    augmented[:2] = points.T
    targets = np.asarray(targets, dtype=np.float32)
    coefficients = np.empty((len(targets), 3), dtype=np.float32)
    coefficients[:, :2] = -2.0 * targets
    coefficients[:, 2] = np.einsum("ij,ij->i", targets, targets)
    columns = int(np.clip(_DISTANCE_BLOCK_ELEMENTS // len(targets), 64, 4096))
    product = np.empty((len(targets), min(columns, len(points))), dtype=np.float32)
    best = np.empty(len(points), dtype=np.float32)
    for start in range(0, len(points), columns):
        block = augmented[:, start : start + columns]
        out = product[:, : block.shape[1]]
        np.matmul(coefficients, block, out=out)
        np.min(out, axis=0, out=best[start : start + block.shape[1]])
    best += np.einsum("ij,ij->j", augmented[:2], augmented[:2])
    return np.sqrt(np.maximum(best, 0.0)).astype(np.float64)


def paper_labels(sample_d: np.ndarray, hit_ranges: np.ndarray, settings: SamplingSettings) -> np.ndarray:
    """The paper's h = |d - d_lidar| - delta per ray, clipped above; (R,) hits x (S,) d -> (R*S,)."""
    h = np.abs(sample_d[None, :] - hit_ranges[:, None]) - settings.delta  # inf for a free ray
    return np.minimum(h, settings.label_clip).ravel()


def nearest_return_labels(
    local_points: np.ndarray, local_returns: np.ndarray, settings: SamplingSettings
) -> np.ndarray:
    """h = (distance to the nearest return) - delta, clipped above; points relative to the robot."""
    h = nearest_distances(local_points, local_returns) - settings.delta
    return np.minimum(h, settings.label_clip)


def windowed_nearest_distances(
    local_points: np.ndarray,
    sample_d: np.ndarray,
    local_returns: np.ndarray,
    return_ranges: np.ndarray,
    reach: float,
    group_columns: int,
) -> np.ndarray:
    """nearest_distances of samples laid out ray by ray (rows r * S + s, at sample_d[s] from the
    robot), where it is below reach; elsewhere possibly a larger value (inf: no return near).

    A return at range r from the robot is at least |d - r| from a sample at distance d. Per group
    of group_columns sample distances only the returns whose range is within reach of the group
    take part: a sample's nearest return, where it is nearer than reach, is among them, and its
    distance is computed as in nearest_distances (the same products, the same float32 values).
    """
    n_per_ray = len(sample_d)
    grid = local_points.reshape(-1, n_per_ray, 2)
    out = np.full((len(grid), n_per_ray), np.inf)
    if len(local_returns) == 0 or len(grid) == 0:
        return out.ravel()
    order = np.argsort(return_ranges, kind="stable")
    ranges, returns = return_ranges[order], local_returns[order]
    for start in range(0, n_per_ray, group_columns):
        stop = min(start + group_columns, n_per_ray)
        lo = np.searchsorted(ranges, sample_d[start] - reach, side="left")
        hi = np.searchsorted(ranges, sample_d[stop - 1] + reach, side="right")
        if hi > lo:
            d = nearest_distances(grid[:, start:stop].reshape(-1, 2), returns[lo:hi])
            out[:, start:stop] = d.reshape(len(grid), stop - start)
    return out.ravel()


def windowed_nearest_return_labels(
    local_points: np.ndarray,
    sample_d: np.ndarray,
    local_returns: np.ndarray,
    return_ranges: np.ndarray,
    settings: SamplingSettings,
) -> np.ndarray:
    """nearest_return_labels of samples laid out ray by ray, each from the returns that can give it
    a label below label_clip (range within delta + label_clip of its distance): the same labels."""
    reach = settings.delta + settings.label_clip + _BOUND_MARGIN
    d = windowed_nearest_distances(local_points, sample_d, local_returns, return_ranges, reach, _LABEL_GROUP_COLUMNS)
    return np.minimum(d - settings.delta, settings.label_clip)


def nearest_return_negative_labels(
    local_points: np.ndarray,
    sample_d: np.ndarray,
    local_returns: np.ndarray,
    return_ranges: np.ndarray,
    settings: SamplingSettings,
) -> np.ndarray:
    """min(nearest_return_labels, 0) of samples laid out ray by ray, from only the returns that can
    make a sample unsafe (range within delta of its distance): exact where h < 0, else 0."""
    reach = settings.delta + _BOUND_MARGIN
    d = windowed_nearest_distances(local_points, sample_d, local_returns, return_ranges, reach, _NEGATIVE_GROUP_COLUMNS)
    return np.minimum(d - settings.delta, 0.0)


class _Labeler:
    """The labels of one scan's samples, computed on demand: all, a subset, or min(h, 0)."""

    def __init__(self, local, sample_d, hit_ranges, local_returns, return_ranges, settings):
        self._local, self._sample_d, self._hit_ranges = local, sample_d, hit_ranges
        self._returns, self._return_ranges, self._settings = local_returns, return_ranges, settings
        self._labels: np.ndarray | None = None
        self._negative: np.ndarray | None = None
        self.label_ms = 0.0

    def labels(self) -> np.ndarray:
        if self._labels is None:
            start, s = time.perf_counter(), self._settings
            if s.labeling == "paper":
                labels = paper_labels(self._sample_d, self._hit_ranges, s)
            else:
                labels = windowed_nearest_return_labels(
                    self._local, self._sample_d, self._returns, self._return_ranges, s
                )
            self._labels = labels
            self.label_ms += 1e3 * (time.perf_counter() - start)
        return self._labels

    def labels_at(self, idx: np.ndarray) -> np.ndarray:
        if self._labels is not None or self._settings.labeling == "paper":
            return self.labels()[idx]
        start = time.perf_counter()
        labels = nearest_return_labels(self._local[idx], self._returns, self._settings)
        self.label_ms += 1e3 * (time.perf_counter() - start)
        return labels

    def negative_labels(self) -> np.ndarray:
        if self._negative is None:
            if self._labels is not None or self._settings.labeling == "paper":
                self._negative = np.minimum(self.labels(), 0.0)
            else:
                start = time.perf_counter()
                negative = nearest_return_negative_labels(
                    self._local, self._sample_d, self._returns, self._return_ranges, self._settings
                )
                self._negative = negative
                self.label_ms += 1e3 * (time.perf_counter() - start)
        return self._negative


def sample_scan(scan: Scan, pose: Pose, settings: SamplingSettings = SamplingSettings()) -> Samples:
    """Samples of one scan taken at pose (Algorithm 2, vectorized); labelled when asked (Samples)."""
    rays = _valid_rays(scan, pose)
    every = np.stack([np.cos(rays.angles), np.sin(rays.angles)], axis=1)  # (R, 2) global
    directions = every[:: settings.ray_stride]  # the sampled rays; every ray's return labels them
    sample_d = settings.d_max * np.arange(1, settings.samples_per_ray + 1) / settings.samples_per_ray
    # x and y each as one outer product (a broadcast over the last axis of 2 was 4x slower)
    local = np.empty((len(directions), len(sample_d), 2))
    np.multiply(directions[:, 0, None], sample_d[None, :], out=local[:, :, 0])
    np.multiply(directions[:, 1, None], sample_d[None, :], out=local[:, :, 1])
    local = local.reshape(-1, 2)
    distances = np.broadcast_to(sample_d, (len(directions), len(sample_d))).ravel()

    has_return = np.isfinite(rays.hit_ranges)
    local_returns = every[has_return] * rays.hit_ranges[has_return, None]
    reach = settings.d_max + settings.delta + settings.label_clip
    near = rays.hit_ranges[has_return] <= reach
    sampled_hits = rays.hit_ranges[:: settings.ray_stride]  # the paper's labels: each sampled ray's own return
    labeler = _Labeler(local, sample_d, sampled_hits, local_returns[near], rays.hit_ranges[has_return][near], settings)
    origin = np.array([pose.x, pose.y], dtype=np.float64)
    points = np.empty_like(local)
    np.add(local[:, 0], origin[0], out=points[:, 0])
    np.add(local[:, 1], origin[1], out=points[:, 1])
    return Samples(
        points=points,
        distances=distances.copy(),
        origin=origin,
        returns=local_returns + origin,
        stamp=float(scan.stamp),
        _labeler=labeler,
    )
