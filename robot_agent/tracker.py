"""Moving obstacles from the robot's own scans, tracked with a constant-velocity Kalman filter, for
the NMPC's time-varying barrier condition per track (docs/decisions.md, "Navigation: moving
obstacles"; robot_agent.nmpc):

    scan, pose -> clusters of consecutive returns (gap < track_cluster_gap, small: not a wall)
               -> dynamic: the mean evidence of the cells its returns land in (the local
                  planner's grid, before this scan) is below track_static_evidence -> new tracks
               -> every small cluster may update the track it is nearest to (within the gate)
               -> tracks mostly updated by dynamic clusters and faster than track_min_speed,
                  nearest first, for the NMPC

Why evidence, and whole clusters: a static pillar's cells saturate (evidence 6, a hit per grid
update) within about a second; a disc crossing at 0.15 m/s never stays long enough in a 10 cm
cell (measured mean evidence 2.0-3.4 against 6.0 for a pillar beside it). Judged by seen-free
cells instead, only the disc's leading edge qualified (14 of 40 updates), and after one miss a
pillar's grazed edge did too. Nothing is communicated: other robots are tracks like any moving
obstacle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from robot_agent.observation import Pose, Scan


@dataclass(frozen=True)
class TrackerSettings:
    """The moving-obstacle tracker (robot_agent.tracker); the NMPC uses at most track_slots of its tracks."""

    track_cluster_gap: float = 0.25
    """Gap between returns that starts a new cluster, m.
    Between the returns of consecutive rays."""
    track_min_points: int = 3
    """Clusters of fewer returns are noise."""
    track_max_radius: float = 0.5
    """Largest cluster radius of an object, m.
    Clusters reaching farther than this from their centroid are walls, not objects."""
    track_static_evidence: float = 4.0
    """Grid evidence at which a cluster is static.
    The mean evidence of the cluster's cells; below it, the cluster may move.
    The grid saturates at 6, and a hit adds 1 per update."""
    track_gate: float = 0.5
    """Farthest a cluster may be from a track's prediction, m.
    A cluster farther away does not update the track."""
    track_lifetime_s: float = 1.0
    """A track not updated for this long is dropped, s."""
    track_confirm: int = 3
    """Updates before a track is reported."""
    track_accel_std: float = 0.5
    """Process noise: white acceleration, m/s^2."""
    track_measurement_std: float = 0.05
    """Centroid noise, m."""
    track_min_speed: float = 0.05
    """Tracks slower than this are left to the barrier, m/s.
    To the learned (static) barrier."""
    track_dynamic_ratio: float = 0.5
    """Share of moving updates that makes a track moving.
    The share of a track's updates from clusters seen moving.
    A pillar's edge lands in a grazed free cell now and then, a moving disc's every scan."""
    track_range: float = 3.0
    """Tracks within this distance go to the NMPC, m.
    Farther ones are not given to it."""

    def __post_init__(self) -> None:
        positive = (self.track_cluster_gap, self.track_max_radius, self.track_gate, self.track_lifetime_s)
        if not all(v > 0 for v in positive) or self.track_min_points < 1 or self.track_confirm < 1:
            raise ValueError("track_cluster_gap, track_max_radius, track_gate, track_lifetime_s > 0; counts >= 1")
        if not (self.track_min_speed >= 0 and self.track_range > 0):
            raise ValueError("track_min_speed >= 0, track_range > 0")
        if not 0.0 <= self.track_dynamic_ratio <= 1.0:
            raise ValueError("0 <= track_dynamic_ratio <= 1")
        if not (self.track_accel_std > 0 and self.track_measurement_std > 0):
            raise ValueError("track_accel_std and track_measurement_std must be > 0")


@dataclass
class Track:
    """One moving obstacle: state (x, y, vx, vy) with its covariance, radius, bookkeeping."""

    ident: int
    state: np.ndarray
    covariance: np.ndarray
    radius: float
    stamp: float  # time of the last update
    t: float  # time the state is predicted to
    updates: int = 1
    dynamic_updates: int = 1  # updates by a cluster that was itself seen moving

    @property
    def position(self) -> np.ndarray:
        return self.state[:2]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[2:]

    def predicted(self, dt: float) -> np.ndarray:
        return self.state[:2] + dt * self.state[2:]


def _cluster_breaks(points: np.ndarray, gap: float) -> tuple[np.ndarray, bool]:
    """Where the returns (in ray order, at least one) split into clusters: the indices that start
    one (consecutive returns farther apart than `gap`), and whether the last cluster joins the
    first (the scan wraps around between them)."""
    breaks = np.nonzero(np.hypot(*np.diff(points, axis=0).T) > gap)[0] + 1
    return breaks, len(breaks) > 0 and math.dist(points[0], points[-1]) <= gap


def cluster_parts(points: np.ndarray, gap: float) -> list[np.ndarray]:
    """Indices of the returns (in ray order) split where consecutive returns are farther apart than
    `gap`, the last part joined to the first when the scan wraps around between them."""
    if len(points) == 0:
        return []
    breaks, wraps = _cluster_breaks(points, gap)
    parts = np.split(np.arange(len(points)), breaks)
    if wraps:
        parts[0] = np.concatenate([parts.pop(), parts[0]])
    return parts


def cluster_runs(points: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """The indices of cluster_parts laid out in one array, and each part's size: no array per
    cluster (the safety monitor judges them all at once every step)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    breaks, wraps = _cluster_breaks(points, gap)
    order = np.arange(n)
    sizes = np.diff(breaks, prepend=0, append=n)
    if wraps:  # the last part in front of the first
        order = np.concatenate([order[breaks[-1] :], order[: breaks[-1]]])
        sizes = np.concatenate([[sizes[-1] + sizes[0]], sizes[1:-1]])
    return order, sizes


def occluded(
    ranges: np.ndarray, rays: np.ndarray, first: np.ndarray, last: np.ndarray, margin: float = 0.1
) -> np.ndarray:
    """Per cluster spanning rays[first]..rays[last] (index arrays, (K,)), whether it is cut by
    something in front of it: the ray just outside either end returns closer (by margin) than that
    end. A wall seen between two pillars' shadows is such a piece, and its centroid slides as the
    shadows move."""
    n = len(ranges)
    cut = np.zeros(len(first), dtype=bool)
    for end, outside in ((rays[first], rays[first] - 1), (rays[last], rays[last] + 1)):
        neighbour = ranges[outside % n]
        cut |= np.isfinite(neighbour) & (neighbour < ranges[end] - margin)
    return cut


@dataclass(frozen=True)
class Measurement:
    """One small cluster of this scan: its centroid, the radius that holds its returns, and whether
    it is seen moving (may start a track) or only may update a track it is near."""

    centre: np.ndarray
    radius: float
    dynamic: bool


def scan_points(scan: Scan, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scan's valid returns in the odometry frame in ray order (N, 2), their ray indices, and
    every ray's range (inf where it has no valid return)."""
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    ok = np.isfinite(ranges) & (ranges >= scan.range_min) & (ranges <= scan.range_max)
    angles = scan.angles[ok] + pose.theta
    points = np.column_stack([pose.x + ranges[ok] * np.cos(angles), pose.y + ranges[ok] * np.sin(angles)])
    return points, np.nonzero(ok)[0], np.where(ok, ranges, np.inf)


def measurements(
    points: np.ndarray,
    evidence: Callable[[np.ndarray], np.ndarray],
    s: TrackerSettings,
    rays: np.ndarray | None = None,
    ranges: np.ndarray | None = None,
) -> list:
    """Small, unoccluded clusters of the returns as Measurements (with the rays and ranges of
    scan_points, clusters cut by something in front are left out); dynamic when the mean evidence
    of their cells (evidence(points): the static grid's, 0 where unknown) is below
    track_static_evidence. Specks and occluded clusters are dropped for all clusters at once (cluster_runs),
    before any work per cluster."""
    order, sizes = cluster_runs(points, s.track_cluster_gap)
    if len(sizes) == 0:
        return []
    starts = np.cumsum(sizes) - sizes
    keep = sizes >= s.track_min_points  # fewer returns is noise
    if rays is not None:
        keep &= ~occluded(ranges, rays, order[starts], order[starts + sizes - 1])
    sizes, starts = sizes[keep], starts[keep]
    if len(sizes) == 0:
        return []
    # Each centre and mean evidence by numpy's mean of its own cluster: its summation order (a
    # reduceat's differs in the last bit, and a track 1e-16 m elsewhere turned a standard-suite
    # doorway episode into a timeout).
    clusters = [points[order[a : a + k]] for a, k in zip(starts, sizes)]
    centres = np.array([cluster.mean(axis=0) for cluster in clusters])
    kept = np.concatenate(clusters)
    offsets = kept - np.repeat(centres, sizes, axis=0)
    bounds = np.cumsum(sizes) - sizes  # each cluster's first row in kept
    radii = np.maximum.reduceat(np.hypot(offsets[:, 0], offsets[:, 1]), bounds)
    cell_evidence = evidence(kept)  # per point: one lookup for every cluster, each mean over its own rows
    return [
        Measurement(centre, float(radius), float(np.mean(cell_evidence[a : a + k])) < s.track_static_evidence)
        for a, k, centre, radius in zip(bounds, sizes, centres, radii)
        if radius <= s.track_max_radius
    ]


class Tracker:
    """`step(scan, pose, evidence) -> confirmed tracks`; evidence(points) is the static grid's
    evidence at world points (before this scan), 0 where unknown."""

    def __init__(self, settings: TrackerSettings = TrackerSettings()):
        self.s = settings
        self.tracks: list[Track] = []
        self._next = 0

    def step(self, scan: Scan, pose: Pose, evidence: Callable[[np.ndarray], np.ndarray]) -> list[Track]:
        points, rays, ranges = scan_points(scan, pose)
        return self.update(measurements(points, evidence, self.s, rays, ranges), scan.stamp)

    def update(self, found: list[Measurement], t: float) -> list[Track]:
        """Predict every track to t, associate each measurement with the nearest prediction within
        the gate (greedy, nearest first), correct; dynamic measurements left over start tracks."""
        for track in self.tracks:
            self._predict(track, t)
        pairs = sorted(
            (math.dist(m.centre, tr.position), i, j)
            for j, m in enumerate(found)
            for i, tr in enumerate(self.tracks)
            if math.dist(m.centre, tr.position) <= self.s.track_gate
        )
        free, used = set(range(len(self.tracks))), set()
        for _, i, j in pairs:
            if i in free and j not in used:
                free.discard(i)
                used.add(j)
                self._correct(self.tracks[i], found[j], t)
        for j, m in enumerate(found):
            if j not in used and m.dynamic:
                covariance = np.diag([self.s.track_measurement_std**2] * 2 + [1.0, 1.0])
                self.tracks.append(Track(self._next, np.array([*m.centre, 0.0, 0.0]), covariance, m.radius, t, t))
                self._next += 1
        self.tracks = [tr for tr in self.tracks if t - tr.stamp <= self.s.track_lifetime_s]
        return [tr for tr in self.tracks if tr.updates >= self.s.track_confirm]

    def moving(self, x: float, y: float, slots: int) -> list[Track]:
        """The confirmed tracks faster than track_min_speed within track_range of (x, y), nearest
        first, at most `slots` of them: what the NMPC constrains."""
        near = [
            (math.hypot(tr.position[0] - x, tr.position[1] - y) - tr.radius, tr)
            for tr in self.tracks
            if tr.updates >= self.s.track_confirm
            and tr.dynamic_updates >= self.s.track_dynamic_ratio * tr.updates
            and float(np.hypot(*tr.velocity)) >= self.s.track_min_speed
        ]
        near = sorted((d, tr.ident, tr) for d, tr in near if d <= self.s.track_range)
        return [tr for _, _, tr in near[:slots]]

    def _predict(self, track: Track, t: float) -> None:
        dt = t - track.t
        if dt <= 0.0:
            return
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q = self.s.track_accel_std**2 * np.array(
            [
                [dt**4 / 4, 0, dt**3 / 2, 0],
                [0, dt**4 / 4, 0, dt**3 / 2],
                [dt**3 / 2, 0, dt**2, 0],
                [0, dt**3 / 2, 0, dt**2],
            ]
        )
        track.state = f @ track.state
        track.covariance = f @ track.covariance @ f.T + q
        track.t = t

    def _correct(self, track: Track, m: Measurement, t: float) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        innovation = np.asarray(m.centre) - h @ track.state
        s = h @ track.covariance @ h.T + np.eye(2) * self.s.track_measurement_std**2
        gain = track.covariance @ h.T @ np.linalg.inv(s)
        track.state = track.state + gain @ innovation
        track.covariance = (np.eye(4) - gain @ h) @ track.covariance
        track.radius = max(m.radius, 0.9 * track.radius)  # a partial view shrinks it slowly
        track.stamp = t
        track.updates += 1
        track.dynamic_updates += int(m.dynamic)
