"""Vectorized 2-D LiDAR ray casting of many robots at once, in closed form per primitive.

Rays of every robot are cast in one batch. Each (robot, primitive) pair within range_max
contributes only the rays inside the angular window the primitive covers as seen from that
robot (an edge: the sweep between its end points; a circle: bearing +- asin(r / d)); those rays
are tested in closed form and folded into the ranges with one np.minimum.at. So the cost grows
with the rays that can hit something, not with rays x primitives.
"""

from __future__ import annotations

import numpy as np


def ray_angles(rays: int) -> np.ndarray:
    """Beam angles relative to the heading: angle_min = 0, angle_increment = 2 pi / rays."""
    return np.arange(rays) * (2 * np.pi / rays)


def cast_rays(
    origins: np.ndarray,
    headings: np.ndarray,
    rays: int,
    range_max: float,
    circles: np.ndarray,
    edges: np.ndarray,
    exclude_circle: np.ndarray | None = None,
) -> np.ndarray:
    """(N, rays) distance to the first hit along each ray, +inf where nothing is within range_max.

    origins (N, 2), headings (N,), circles (C, 3) = cx cy r, edges (M, 4) = x1 y1 x2 y2;
    exclude_circle (N,) is the index of each robot's own body in circles (-1 for none).
    A ray starting inside a circle reads 0.
    """
    origins = np.asarray(origins, float).reshape(-1, 2)
    headings = np.asarray(headings, float).reshape(-1)
    beams = ray_angles(rays)
    frame = _RobotFrames(origins, headings, np.cos(beams), np.sin(beams))
    ranges = np.full((len(origins), rays), np.inf)
    flat = ranges.reshape(-1)
    for index, t in (
        _edge_hits(frame, rays, range_max, np.asarray(edges, float).reshape(-1, 4)),
        _circle_hits(frame, rays, range_max, np.asarray(circles, float).reshape(-1, 3), exclude_circle),
    ):
        np.minimum.at(flat, index, t)
    ranges[ranges > range_max] = np.inf
    return ranges


class _RobotFrames:
    """World points expressed in each robot's frame (origin at its LiDAR, x along its heading)."""

    def __init__(self, origins, headings, beam_cos, beam_sin):
        self.origins = origins
        self.cos, self.sin = np.cos(headings)[:, None], np.sin(headings)[:, None]
        self.beam_cos, self.beam_sin = beam_cos, beam_sin

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, K) local coordinates of K world points (x, y)."""
        dx = x[None, :] - self.origins[:, 0:1]
        dy = y[None, :] - self.origins[:, 1:2]
        return self.cos * dx + self.sin * dy, self.cos * dy - self.sin * dx


def _window_rays(robot, start, width, rays):
    """Expand each (robot, angular window [start, start + width]) into the beams inside it.

    start is relative to the heading. Returns (pair, flat index robot * rays + k, k); the window is
    widened by a hair so that rounding never drops a beam the exact test would accept.
    """
    inc = 2 * np.pi / rays
    first = np.ceil(start / inc - 1e-7).astype(int)
    last = np.floor((start + width) / inc + 1e-7).astype(int)
    count = np.clip(last - first + 1, 0, rays)
    pair = np.repeat(np.arange(len(robot)), count)
    offset = np.arange(len(pair)) - np.repeat(np.cumsum(count) - count, count)
    k = (first[pair] + offset) % rays
    return pair, robot[pair] * rays + k, k


_NONE = (np.zeros(0, int), np.zeros(0))


def _edge_hits(frame: _RobotFrames, rays, range_max, edges):
    """Ray t d meets segment a + s e where t = (a x e) / (d x e), s = (a x d) / (d x e) (robot frame)."""
    if not len(edges):
        return _NONE
    ax, ay = frame.local(edges[:, 0], edges[:, 1])  # (N, M) end points in each robot's frame
    bx, by = frame.local(edges[:, 2], edges[:, 3])
    ex, ey = bx - ax, by - ay
    # distance from the origin to the segment: no ray can hit an edge beyond range_max
    s0 = np.clip(-(ax * ex + ay * ey) / np.maximum(ex * ex + ey * ey, 1e-18), 0.0, 1.0)
    near = np.hypot(ax + s0 * ex, ay + s0 * ey) <= range_max
    robot, edge = np.nonzero(near)
    if not len(robot):
        return _NONE
    ax, ay, ex, ey = ax[robot, edge], ay[robot, edge], ex[robot, edge], ey[robot, edge]
    bearing_a = np.arctan2(ay, ax)
    sweep = np.arctan2(ax * (ay + ey) - ay * (ax + ex), ax * (ax + ex) + ay * (ay + ey))  # angle a -> b
    start = np.where(sweep >= 0, bearing_a, bearing_a + sweep)
    pair, index, k = _window_rays(robot, start, np.abs(sweep), rays)
    dx, dy = frame.beam_cos[k], frame.beam_sin[k]
    qx, qy, ex, ey = ax[pair], ay[pair], ex[pair], ey[pair]
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qx * ey - qy * ex) / den
        s = (qx * dy - qy * dx) / den
    hit = (np.abs(den) > 1e-12) & (t >= 0) & (s >= 0) & (s <= 1)
    return index[hit], t[hit]


def _circle_hits(frame: _RobotFrames, rays, range_max, circles, exclude_circle):
    """Ray t d meets circle |x - c| = r at t = b - sqrt(b^2 - c), b = d.c, c = |c|^2 - r^2 (robot frame)."""
    if not len(circles):
        return _NONE
    cx, cy = frame.local(circles[:, 0], circles[:, 1])  # (N, C) centres in each robot's frame
    r = np.broadcast_to(circles[None, :, 2], cx.shape)
    d = np.hypot(cx, cy)
    candidate = d - r <= range_max
    if exclude_circle is not None:
        own = np.asarray(exclude_circle)
        rows = np.flatnonzero(own >= 0)
        candidate[rows, own[rows]] = False
    robot, circle = np.nonzero(candidate)
    if not len(robot):
        return _NONE
    cx, cy, r, d = cx[robot, circle], cy[robot, circle], r[robot, circle], d[robot, circle]
    inside = d <= r
    half_width = np.where(inside, np.pi, np.arcsin(np.clip(r / np.maximum(d, 1e-12), 0.0, 1.0)))
    pair, index, k = _window_rays(robot, np.arctan2(cy, cx) - half_width, 2 * half_width, rays)
    b = cx[pair] * frame.beam_cos[k] + cy[pair] * frame.beam_sin[k]
    disc = b * b - (d * d - r * r)[pair]
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    inside = inside[pair]
    t = np.where(inside, 0.0, t)
    hit = inside | ((disc >= 0) & (t >= 0))
    return index[hit], t[hit]
