"""Algorithm 2 of the paper: points sampled along every LiDAR ray, labelled with the barrier value.

S samples per ray at d = d_max * s / S, s = 1..S, at x_c + R(theta) d (cos a, sin a) in the
global frame; h >= 0 means safe, h < 0 unsafe. Two labelings (`SamplingSettings.labeling`):

- "paper": h = |d - d_lidar| - delta along each ray alone (the paper's Eq. 2). It is not a
  function of position: a point on a ray that just misses an obstacle is labelled safe 1 cm
  beside it, and near the robot the rays contradict each other. Kept for comparison.
- "nearest_return" (default): h = (distance from the sample to the nearest LiDAR return) - delta,
  a function of position (the distance field of the returns), so the rays agree. The issue's
  probe found it safe where "paper" collided; so did the closed loop here (tests/closed_loop.py on
  deploy/scenarios/scenario1_static.toml, default controller): nearest_return reached the goal
  in 24.6 s, least clearance 0.087 m, no fallback; paper collided after 4.7 s. The network also
  cannot fit the paper's labels (see robot_agent.barrier).

Decisions on readings (REP-117):
- +inf, or finite above range_max: no return, the ray is free up to d_max. Its samples are
  labelled by the other rays' returns (nearest_return) or get label_clip (paper). Labels are
  clipped above at label_clip (both labelings), so a free ray neither teaches "infinitely safe"
  nor draws a phantom ring at d_max (the probe tried both and both failed).
- -inf, or 0 < range < range_min: something is closer than the sensor can measure: a return at
  range_min.
- NaN, 0 and negative: invalid, the ray is skipped (no samples, no return).
- Returns farther than d_max + delta + label_clip cannot change a clipped label of any sample,
  so they are dropped: the result is exactly the full computation.
- Behind an obstacle ("shadow") both labelings call the unseen space safe once it is farther
  than delta from a return; with `occluded_unsafe` nearest_return labels samples beyond their
  own ray's return at most -delta instead (off by default: the wedge edges contradict the
  neighbouring free rays, and the unsafe band in front of every return is what keeps the robot
  out; the interior of an obstacle farther than delta from its seen face is never reachable
  without crossing that band).

Speed (one thread, 360 rays x 50 samples = 18,000 samples): nearest_return labels by a blocked
float32 |a|^2 + |b|^2 - 2ab distance (error < 2e-4 m), one BLAS product of the augmented points
(x, y, 1) per block; it beat naive numpy broadcasting, scipy's cKDTree (and scipy is not a
dependency), torch.cdist and torch addmm + amin (figures in docs/decisions.md). Paper labels
are far cheaper. `label_bound_stride` skips the distances of labels a bound proves clipped:
worth it in open space only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from robot_agent.observation import Pose, Scan

Labeling = Literal["nearest_return", "paper"]

#: Rows of samples per block in the nearest-return distance (keeps the block in cache).
_DISTANCE_BLOCK_ROWS = 512
#: Metres added to the clipping distance before a bound may call a label clipped: five times the
#: float32 distance's error, so a label given by the bound is the one the full computation gives.
_BOUND_MARGIN = 1e-3


@dataclass(frozen=True)
class SamplingSettings:
    """How the scan is turned into labelled training samples. Defaults: the paper / DESIGN section 6."""

    samples_per_ray: int = 50
    """S, samples per ray, at d = d_max * s / S for s = 1..S."""
    d_max: float = 1.5
    """Sampling range in metres, independent of the LiDAR's range_max (DESIGN section 6)."""
    delta: float = 0.2
    """Half width of the unsafe band around a return, metres (> the robot's radius, 0.105)."""
    labeling: Labeling = "nearest_return"
    """"nearest_return" (position-consistent, the default) or "paper" (per-ray |d - d_lidar| - delta)."""
    label_clip: float = 0.75
    """Labels are clipped above at this value (d_max / 2): far-from-everything is just "safe"."""
    occluded_unsafe: bool = False
    """nearest_return only: label samples beyond their own ray's return at most -delta (shadows unsafe)."""
    label_bound_stride: int = 1
    """nearest_return only, for open spaces: k > 1 first computes the distance to the nearest
    return on every k-th sample of each ray; a sample whose label that bound proves clipped (the
    distance field is 1-Lipschitz) gets label_clip without its own distance. The labels are the
    full computation's; only the cost changes: it pays where most labels are clipped (a 6 x 6 m
    empty room: 2.1 -> 0.9 ms with k = 5), not among obstacles (1 ms more). 1: every distance."""

    def __post_init__(self) -> None:
        if self.samples_per_ray < 1:
            raise ValueError(f"samples_per_ray must be >= 1, got {self.samples_per_ray}")
        if self.label_bound_stride < 1:
            raise ValueError(f"label_bound_stride must be >= 1, got {self.label_bound_stride}")
        if not (self.d_max > 0 and self.delta > 0 and self.label_clip > 0):
            raise ValueError("d_max, delta and label_clip must be positive")
        if self.labeling not in ("nearest_return", "paper"):
            raise ValueError(f"labeling must be 'nearest_return' or 'paper', got {self.labeling!r}")


@dataclass(frozen=True)
class Samples:
    """Labelled samples of one scan. N = (valid rays) x S; rows ray by ray, near to far."""

    points: np.ndarray
    """(N, 2) global positions, metres."""
    labels: np.ndarray
    """(N,) barrier labels h, >= 0 safe."""
    distances: np.ndarray
    """(N,) distance of each sample from the robot (the scan origin), metres."""
    origin: np.ndarray
    """(2,) the robot's position at the scan (the scan origin), global frame."""
    returns: np.ndarray
    """(M, 2) global positions of the LiDAR returns used for labelling."""
    stamp: float
    """The scan's stamp, seconds."""

    def __len__(self) -> int:
        return len(self.labels)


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

    |a|^2 + |b|^2 - 2 a.b in float32, blocked: per block one BLAS product of the points
    augmented with a 1, (x, y, 1), by the targets' (-2 bx, -2 by, |b|^2), which gives
    |b|^2 - 2 a.b in one pass over the block (then its row minimum), instead of an (N, M, 2)
    temporary. Coordinates should be small (relative to the robot): the cancellation error is
    then below 2e-4 m, and only where the distance itself is near zero.
    """
    if len(targets) == 0:
        return np.full(len(points), np.inf)
    augmented = np.ones((len(points), 3), dtype=np.float32)
    augmented[:, :2] = points
    targets = np.asarray(targets, dtype=np.float32)
    coefficients = np.empty((3, len(targets)), dtype=np.float32)
    coefficients[:2] = -2.0 * targets.T
    coefficients[2] = np.einsum("ij,ij->i", targets, targets)
    best = np.empty(len(points), dtype=np.float32)
    for start in range(0, len(points), _DISTANCE_BLOCK_ROWS):
        block = augmented[start : start + _DISTANCE_BLOCK_ROWS]
        np.min(block @ coefficients, axis=1, out=best[start : start + len(block)])
    best += np.einsum("ij,ij->i", augmented[:, :2], augmented[:, :2])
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


def bounded_nearest_return_labels(
    local_points: np.ndarray, local_returns: np.ndarray, samples_per_ray: int, settings: SamplingSettings
) -> np.ndarray:
    """nearest_return_labels of samples laid out ray by ray (rows r * S + s, at d = d_max (s + 1) / S),
    computing the distance only where the label is not provably clipped.

    The distance is first computed at every k-th sample of each ray (k = label_bound_stride). A
    sample at |s - c| d_max / S along its ray from such a sample c is at least dist(c) minus that
    far from every return; where that lower bound reaches delta + label_clip (+ _BOUND_MARGIN)
    its label is label_clip, as the full computation would find. The others are computed as in
    nearest_return_labels, so every label is the same.
    """
    k, n_per_ray = settings.label_bound_stride, samples_per_ray
    if k <= 1 or n_per_ray <= k or len(local_returns) == 0 or len(local_points) == 0:
        return nearest_return_labels(local_points, local_returns, settings)
    grid = local_points.reshape(-1, n_per_ray, 2)
    centres = np.arange(k // 2, n_per_ray, k)
    centre_d = nearest_distances(grid[:, centres].reshape(-1, 2), local_returns).reshape(len(grid), len(centres))
    index = np.arange(n_per_ray)
    owner = np.clip(np.rint((index - k // 2) / k).astype(int), 0, len(centres) - 1)
    gap = np.abs(index - centres[owner]) * (settings.d_max / n_per_ray)
    bound = centre_d[:, owner] - gap[None, :]  # (R, S) lower bound of each sample's distance
    todo = (bound < settings.delta + settings.label_clip + _BOUND_MARGIN).ravel()
    labels = np.full(len(local_points), float(settings.label_clip))
    if todo.any():
        labels[todo] = nearest_return_labels(local_points[todo], local_returns, settings)
    return labels


def sample_scan(scan: Scan, pose: Pose, settings: SamplingSettings = SamplingSettings()) -> Samples:
    """Samples and labels of one scan taken at pose (Algorithm 2, vectorized)."""
    rays = _valid_rays(scan, pose)
    directions = np.stack([np.cos(rays.angles), np.sin(rays.angles)], axis=1)  # (R, 2) global
    sample_d = settings.d_max * np.arange(1, settings.samples_per_ray + 1) / settings.samples_per_ray
    local = (directions[:, None, :] * sample_d[None, :, None]).reshape(-1, 2)
    distances = np.broadcast_to(sample_d, (len(rays.angles), len(sample_d))).ravel()

    has_return = np.isfinite(rays.hit_ranges)
    local_returns = directions[has_return] * rays.hit_ranges[has_return, None]
    if settings.labeling == "paper":
        labels = paper_labels(sample_d, rays.hit_ranges, settings)
    else:
        reach = settings.d_max + settings.delta + settings.label_clip
        near = rays.hit_ranges[has_return] <= reach
        labels = bounded_nearest_return_labels(local, local_returns[near], settings.samples_per_ray, settings)
        if settings.occluded_unsafe:
            shadow = (sample_d[None, :] > rays.hit_ranges[:, None]).ravel()
            labels[shadow] = np.minimum(labels[shadow], -settings.delta)

    origin = np.array([pose.x, pose.y], dtype=np.float64)
    return Samples(
        points=local + origin,
        labels=labels,
        distances=distances.copy(),
        origin=origin,
        returns=local_returns + origin,
        stamp=float(scan.stamp),
    )
