"""Moving obstacles from the robot's own scans: returns that land where the scans saw free space,
clustered along the scan, tracked with a constant-velocity Kalman filter (issue 9, part 2).

    scan, pose, static grid -> dynamic returns (in a cell the grid holds as free) -> clusters
    (consecutive rays, gap < cluster_gap) -> tracks (nearest neighbour within gate, CV filter)

Only estimation: the NMPC does not use the tracks yet (the time-varying barrier condition per
track is not built). Nothing is communicated: other robots are tracks like any moving obstacle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_agent.observation import Pose, Scan


@dataclass(frozen=True)
class TrackerSettings:
    cluster_gap: float = 0.25
    """Two returns of consecutive rays farther apart than this, m, start a new cluster."""
    min_points: int = 3
    """Clusters of fewer returns are noise."""
    gate: float = 0.5
    """A cluster farther than this from a track's prediction, m, does not update it."""
    lifetime_s: float = 1.0
    """A track not updated for this long is dropped."""
    confirm: int = 3
    """Updates before a track is reported."""
    accel_std: float = 0.5
    """Process noise: white acceleration, m/s^2."""
    measurement_std: float = 0.05
    """Centroid noise, m."""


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

    @property
    def position(self) -> np.ndarray:
        return self.state[:2]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[2:]

    def predicted(self, dt: float) -> np.ndarray:
        return self.state[:2] + dt * self.state[2:]


def clusters(points: np.ndarray, settings: TrackerSettings) -> list[np.ndarray]:
    """Split returns (in ray order) where consecutive ones are farther apart than cluster_gap."""
    if len(points) == 0:
        return []
    gaps = np.hypot(*np.diff(points, axis=0).T) > settings.cluster_gap
    parts = np.split(points, np.nonzero(gaps)[0] + 1)
    if len(parts) > 1 and math.dist(parts[0][0], parts[-1][-1]) <= settings.cluster_gap:  # wraps around
        parts[0] = np.vstack([parts.pop(), parts[0]])
    return [p for p in parts if len(p) >= settings.min_points]


class Tracker:
    """`step(scan, pose, is_free) -> confirmed tracks`; is_free(points) says which world points the
    static grid holds as free (before this scan)."""

    def __init__(self, settings: TrackerSettings = TrackerSettings()):
        self.s = settings
        self.tracks: list[Track] = []
        self._next = 0

    def step(self, scan: Scan, pose: Pose, is_free) -> list[Track]:
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        ok = np.isfinite(ranges) & (ranges >= scan.range_min)
        angles = scan.angles[ok] + pose.theta
        points = np.column_stack([pose.x + ranges[ok] * np.cos(angles), pose.y + ranges[ok] * np.sin(angles)])
        dynamic = points[is_free(points)] if len(points) else points
        return self.update(
            [(c.mean(axis=0), float(np.max(np.hypot(*(c - c.mean(axis=0)).T)))) for c in clusters(dynamic, self.s)],
            scan.stamp,
        )

    def update(self, measurements: list[tuple[np.ndarray, float]], t: float) -> list[Track]:
        """Predict every track to t, associate each measurement (centroid, radius) with the nearest
        prediction within the gate (greedy, nearest first), correct, start tracks for the rest."""
        for track in self.tracks:
            self._predict(track, t)
        free = set(range(len(self.tracks)))
        pairs = sorted(
            (
                (math.dist(m[0], tr.position), i, j)
                for j, m in enumerate(measurements)
                for i, tr in enumerate(self.tracks)
            ),
            key=lambda p: p[0],
        )
        used = set()
        for distance, i, j in pairs:
            if distance > self.s.gate or i not in free or j in used:
                continue
            free.discard(i)
            used.add(j)
            self._correct(self.tracks[i], *measurements[j], t)
        for j, (centre, radius) in enumerate(measurements):
            if j not in used:
                covariance = np.diag([self.s.measurement_std**2] * 2 + [1.0, 1.0])
                self.tracks.append(Track(self._next, np.array([*centre, 0.0, 0.0]), covariance, radius, t, t))
                self._next += 1
        self.tracks = [tr for tr in self.tracks if t - tr.stamp <= self.s.lifetime_s]
        return [tr for tr in self.tracks if tr.updates >= self.s.confirm]

    def _predict(self, track: Track, t: float) -> None:
        dt = t - track.t
        if dt <= 0.0:
            return
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q = self.s.accel_std**2 * np.array(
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

    def _correct(self, track: Track, centre: np.ndarray, radius: float, t: float) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        innovation = np.asarray(centre) - h @ track.state
        s = h @ track.covariance @ h.T + np.eye(2) * self.s.measurement_std**2
        gain = track.covariance @ h.T @ np.linalg.inv(s)
        track.state = track.state + gain @ innovation
        track.covariance = (np.eye(4) - gain @ h) @ track.covariance
        track.radius = max(0.5 * track.radius, radius)
        track.stamp = t
        track.updates += 1
